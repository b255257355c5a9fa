"""docs/results.md's generated blocks: a `kpam reproduce` target's text between its markers."""

from __future__ import annotations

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
