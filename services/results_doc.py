"""docs/results.md's generated blocks: a `kpam reproduce` target's text between its markers."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path("docs/results.md")


def write_results(target: str, text: str, path: Path = RESULTS) -> None:
    """Put ``text`` between the target's markers in docs/results.md (appended with them where absent)."""
    begin, end = f"<!-- reproduce:{target} -->", f"<!-- /reproduce:{target} -->"
    doc = path.read_text()
    block = f"{begin}\n{text}\n{end}"
    if begin in doc and end in doc:
        doc = doc[:doc.index(begin)] + block + doc[doc.index(end) + len(end):]
    else:
        doc = doc.rstrip("\n") + f"\n\n{block}\n"
    path.write_text(doc)


def publish(target: str, text: str, out: Path, provenance: dict, quick: bool, data: dict | None = None) -> None:
    """A `kpam reproduce` target's output: ``out``/TARGET.md, provenance.json (and TARGET.json with ``data``), the text
    printed, and unless ``quick`` put into docs/results.md."""
    (out / f"{target}.md").write_text(text + "\n")
    if data is not None:
        (out / f"{target}.json").write_text(json.dumps(data, indent=1) + "\n")
    (out / "provenance.json").write_text(json.dumps(provenance, indent=1) + "\n")
    print(text)
    if not quick:
        write_results(target, text)
    print(f"kpam reproduce: {out}")
