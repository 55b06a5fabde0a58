"""The API reference builds from the docstrings (pdoc) with every warning an error, and covers every
module of the package."""

import pkgutil
import subprocess
import sys

import mjx_fable


def test_api_reference_builds_without_warnings(tmp_path):
    p = subprocess.run([sys.executable, "-W", "error", "-m", "pdoc", "mjx_fable", "-o", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    modules = [m.name for m in pkgutil.iter_modules(mjx_fable.__path__)]
    assert "render" in modules and "files" in modules
    for name in modules:
        page = tmp_path / "mjx_fable" / f"{name}.html"
        assert page.is_file() and page.stat().st_size > 1000, name
    assert "render_trace" in (tmp_path / "mjx_fable" / "render.html").read_text()
