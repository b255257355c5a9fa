"""`kpam reproduce TARGET`: a thesis result from its command.

    table-4.2, table-4.3             kPAM-SC's episodes (services/sc_tables.py)
    table-8.1, fig-8-2               the keypoint perception under texture switching (services/risk/texture_tables.py)
    table-8.2, table-8.3, fig-8-4    the pipeline's risk campaigns (services/risk/reproduce.py)

`kpam reproduce TARGET --help` gives a target's options.
"""

from __future__ import annotations

import sys

from services import sc_tables
from services.risk import reproduce as risk_reproduce, texture_tables

MAINS = {**{t: sc_tables.main for t in sc_tables.TARGETS}, **{t: risk_reproduce.main for t in risk_reproduce.TARGETS},
         **{t: texture_tables.main for t in texture_tables.TARGETS}}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in MAINS:
        print(__doc__, file=sys.stdout if argv[:1] in (["-h"], ["--help"]) else sys.stderr)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    return MAINS[argv[0]](argv)


if __name__ == "__main__":
    sys.exit(main())
