"""The API reference builds from the docstrings (pdoc) with every warning an error, and covers every
module of the package (its subpackages' included)."""

import pkgutil
import subprocess
import sys

import mjx_fable


def test_api_reference_builds_without_warnings(tmp_path):
    p = subprocess.run([sys.executable, "-W", "error", "-m", "pdoc", "mjx_fable", "-o", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    # (a package's __main__ is the `python -m` entry point, not an API: pdoc gives it no page)
    documented = [m.name for m in pkgutil.walk_packages(mjx_fable.__path__, "mjx_fable.") if not m.name.endswith(".__main__")]
    assert {"mjx_fable.render", "mjx_fable.files", "mjx_fable.physics.mjx", "mjx_fable.study.reproduce"} <= set(documented)
    for name in documented:
        page = tmp_path.joinpath(*name.split(".")).with_suffix(".html")
        assert page.is_file() and page.stat().st_size > 1000, name
    assert "render_trace" in (tmp_path / "mjx_fable" / "render.html").read_text()
    assert "initial_state" in (tmp_path / "mjx_fable" / "physics.html").read_text()


def test_the_code_cites_only_documents_in_the_repository():
    """A docstring or comment that points a reader to a document (docs/..., an UPPER-case page such as
    BENCHMARKS.md, anything under shared/) names a file of this repository (at its root or in docs/);
    lower-case names such as report.md are the files a command writes, not citations."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cite = re.compile(r"(?<![\w/.-])((?:docs/|shared/|[A-Z])[\w/.-]*\.md)\b")
    missing = []
    for folder in ("mjx_fable", "tests", "scripts"):
        for f in sorted((root / folder).rglob("*.py")):
            for n, line in enumerate(f.read_text().splitlines(), 1):
                for m in cite.finditer(line):
                    if not ((root / m.group(1)).is_file() or (root / "docs" / m.group(1)).is_file()):
                        missing.append(f"{f.relative_to(root)}:{n} cites {m.group(1)}")
    assert missing == []
