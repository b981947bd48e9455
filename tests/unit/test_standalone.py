"""The repository stands alone: no tracked file cites a document outside it (the starting design, the
notes or the paper beside the clone), and every citation of a docs/ page by section names a page and a
section that exist (docs/ARCHITECTURE.md says how the code cites it)."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TEXT = {".py", ".md", ".toml", ".yml", ".yaml", ".json", ".json5", ".sh", ".cfg", ".txt", ""}
#: references to files beside the clone; `shared/bin/` is different: tools (zenohd, the Docker set-up)
#: that .ci/run puts on PATH when the machine has them, not something the code cites
OUTSIDE = re.compile(r"(?<![\w-])DESIGN\.md|\bshared/(?!bin\b)[\w.-]+")
CITATION = re.compile(r"(docs/[\w-]+\.md),?\s+[\"']([^\"'\n]{3,60})[\"']")


def tracked() -> list[Path]:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.decode().split("\0")
    here = Path(__file__).resolve()
    return [ROOT / n for n in names if n and (ROOT / n).suffix in TEXT and (ROOT / n).is_file() and (ROOT / n) != here
            and not n.startswith("docs/measurements/")]  # raw measurement output, not prose


def test_nothing_points_outside_the_repository():
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in tracked()
             for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if OUTSIDE.search(line)]
    assert not found, "references to files outside the repository:\n" + "\n".join(found)


def test_section_citations_name_existing_sections():
    files = tracked()
    cited = [(p, m) for p in files for m in CITATION.finditer(p.read_text(errors="replace"))]
    assert len(cited) >= 20  # the code does cite docs/ by section; a broken pattern must not pass silently
    headings = {}
    missing = []
    for p, m in cited:
        page = ROOT / m[1]
        if page not in headings:
            # a section is a heading or a paragraph's bold lead term (`**Limits before decoding**`)
            text = page.read_text() if page.is_file() else None
            headings[page] = None if text is None else {*re.findall(r"^#+ (.+?)\s*$", text, re.M),
                                                        *re.findall(r"^(?:- )?\*\*(.+?)\*\*", text, re.M)}
        if headings[page] is None or m[2] not in headings[page]:
            missing.append(f"{p.relative_to(ROOT)}: {m[0]}")
    assert not missing, "citations of a docs/ page or section that does not exist:\n" + "\n".join(missing)
