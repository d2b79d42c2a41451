"""The repo's Markdown links resolve: every relative link names a file that exists and, with a
``#fragment``, a heading of that file (GitHub's anchor of it), so renaming a section or moving
a result folder cannot silently break README's pointers into docs/ and bench/results/."""

import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped,
    spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@functools.cache  # README links into docs/results.md dozens of times
def anchors(path: Path) -> set[str]:
    out, fence = set(), False
    for line in path.read_text().splitlines():
        fence ^= line.startswith("```")
        if not fence and line.startswith("#"):
            out.add(anchor(line.lstrip("#")))
    return out


def broken_links(md: Path, root: Path = ROOT) -> list[str]:
    """The relative links of one Markdown file that do not resolve, each with the reason."""
    bad = []
    for target in LINK.findall(md.read_text()):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        file, _, frag = target.partition("#")
        dest = md.parent / file if file else md
        if not dest.exists():
            bad.append(f"{md.relative_to(root)}: {target} (no such file)")
        elif frag and dest.suffix == ".md" and frag not in anchors(dest):
            bad.append(f"{md.relative_to(root)}: {target} (no heading with that anchor)")
    return bad


def markdown_files() -> list[Path]:
    """The repo's own Markdown: not what runs write (runs/, data/, logs/) nor hidden caches,
    whose folders are not walked at all."""
    top = [p for p in ROOT.iterdir() if p.name not in ("runs", "data", "logs")]
    top = [p for p in top if not p.name.startswith(".")]
    files = [p for p in top if p.suffix == ".md"]
    return sorted(files + [f for d in top if d.is_dir() for f in d.rglob("*.md")])


def test_every_relative_link_resolves():
    files = markdown_files()
    assert ROOT / "README.md" in files and ROOT / "docs" / "results.md" in files
    bad = [b for md in files for b in broken_links(md)]
    assert not bad, "broken links (fix the link or the heading):\n" + "\n".join(bad)


def test_a_renamed_heading_or_a_missing_file_is_caught(tmp_path):
    (tmp_path / "a.md").write_text(
        "# Where the agent loses `bench/oracle_check.py`\n```\n# not a heading\n```\n"
    )
    md = tmp_path / "b.md"
    md.write_text(
        "[ok](a.md#where-the-agent-loses-benchoracle_checkpy) [gone](a.md#not-a-heading) "
        "[no file](c.md) [web](https://example.org/x#y) [self](#top)\n# Top\n"
    )
    assert broken_links(md, tmp_path) == [
        "b.md: a.md#not-a-heading (no heading with that anchor)",
        "b.md: c.md (no such file)",
    ]


def deviation_files(root: Path = ROOT) -> set[str]:
    """The modules (paths relative to ``root``: the top level and ``bench/``) with a
    ``NOTE(deviation)``; tests, runs and data are not walked."""
    files = [*root.glob("*.py"), *root.glob("bench/*.py")]
    return {str(p.relative_to(root)) for p in files if "NOTE(deviation)" in p.read_text()}


def unlisted_deviations(root: Path = ROOT) -> list[str]:
    """Modules with a ``NOTE(deviation)`` that README's "Deviations from the paper" (the list
    of every one of them) does not name."""
    text = (root / "README.md").read_text()
    section = text.partition("\n## Deviations from the paper\n")[2].partition("\n## ")[0]
    return sorted(f for f in deviation_files(root) if f"`{f}`" not in section)


def test_every_deviation_module_is_in_the_readme_list():
    assert {"mcts.py", "config.py", "rqvae.py"} <= deviation_files()
    missing = unlisted_deviations()
    assert not missing, f"README 'Deviations from the paper' does not name {missing}"


def test_an_unlisted_deviation_is_caught(tmp_path):
    (tmp_path / "a.py").write_text("x = 1  # NOTE(deviation): listed\n")
    (tmp_path / "b.py").write_text("y = 2  # NOTE(deviation): not listed\n")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "t.py").write_text("# NOTE(deviation) in a test: ignored\n")
    (tmp_path / "README.md").write_text(
        "# R\n`b.py` here is outside.\n## Deviations from the paper\n* `a.py` — x\n## More\n"
    )
    assert unlisted_deviations(tmp_path) == ["b.py"]
