"""The README and the docs: short, their links resolve, every command they show parses, and the project speaks of
the software, never of its own making."""

import re
import shlex
from pathlib import Path

import pytest

from sipnav.cli import _modernise, build_parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md")),
         *sorted((ROOT / "data").rglob("README.md"))]


def test_the_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, len(lines)


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_resolves(page):
    text = page.read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: link {target!r} points nowhere"
        if anchor and dest.suffix == ".md":
            slugs = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                     for h in re.findall(r"^#+ (.+)$", dest.read_text(), flags=re.M)}
            assert anchor in slugs, f"{page.name}: anchor #{anchor} not in {dest.name}"


def _commands(text: str):
    """``sipnav ...`` command lines of a page's code blocks (continuation lines joined, comments dropped)."""
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, flags=re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split(" #")[0].strip().lstrip("$ ").strip()
            for part in re.split(r"\s*(?:&&|\|\||;)\s*", line):
                if part.startswith("sipnav ") or part.startswith(".venv/bin/sipnav "):
                    yield part.split("sipnav ", 1)[1]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_command_a_page_shows_parses(page, capsys):
    parser = build_parser()
    for cmd in _commands(page.read_text()):
        if "$(" in cmd:  # a shell substitution fills an argument in: the words around it are checked elsewhere
            cmd = cmd.split("$(")[0] + "X"
        tokens = shlex.split(cmd.replace("...", "X").replace('"X', "X"))
        try:
            parser.parse_args(tokens)
        except SystemExit as exc:
            if exc.code != 0:  # --help exits 0
                pytest.fail(f"{page.name}: 'sipnav {cmd}' does not parse: {capsys.readouterr().err.strip()[-300:]}")
        assert _modernise(tokens) == tokens, f"{page.name}: 'sipnav {cmd}' uses an old spelling"


#: Phrases of a project narrating its own making (a recorded MCAP session, an ONNX Runtime or Zenoh session is fine).
HISTORY = re.compile(
    r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|fourteenth|"
    r"fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth|previous|earlier) session\b"
    r"|\bshipped before\b|\bbefore the fix\b|\bin session \d+|\bsession \d+\b", re.I)
COMMIT = re.compile(r"(?<![0-9a-f])(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,12}(?![0-9a-f])")


def _project_text():
    files = [p for p in PAGES]
    files += [p for p in (ROOT / "src").rglob("*.py")]
    files += [p for p in (ROOT / "tests").rglob("*.py") if p.name != "test_docs.py"]
    return files


def test_no_development_history_in_the_project():
    for path in _project_text():
        text = path.read_text()
        m = HISTORY.search(text)
        assert m is None, f"{path.relative_to(ROOT)}: {m.group(0)!r}"
        generated = (ROOT / "docs" / "results") in path.parents  # results are stamped with the commit that made them
        if path.suffix == ".md" and not generated:  # a hex string in prose is a commit id (hashes: 64 digits)
            for c in COMMIT.finditer(text):
                line = text[text.rfind("\n", 0, c.start()) + 1:text.find("\n", c.end())]
                assert re.search(r"[0-9a-f]{64}|sha256|SHA-256", line), f"{path.relative_to(ROOT)}: {c.group(0)!r}"


def test_the_history_check_can_fail(tmp_path):
    """Seeded defects are caught: a session narration, a commit id, 'shipped before'."""
    for bad in ("the ninth session moved PL", "as shipped before the distillation", "see commit d0ca773b"):
        assert HISTORY.search(bad) or COMMIT.search(bad), bad
    for fine in ("the recorded session.mcap", "an ONNX Runtime session", "sha256 9fdfcf1ba0550a5d"):
        assert not HISTORY.search(fine), fine


def test_the_results_index_names_every_result_file():
    index = (ROOT / "docs" / "results" / "README.md").read_text()
    for path in (ROOT / "docs" / "results").rglob("*"):
        if path.is_file() and path.name not in ("README.md", "MANIFEST.json"):
            assert path.name in index, f"docs/results/README.md does not index {path.relative_to(ROOT)}"
