"""The API reference builds from the docstrings (pdoc) with every warning an error, and covers every
module of the package (its subpackages' included). The deprecated shims of moved modules
(mjx_fable._deprecated.MOVED) get no page; pdoc still imports them to list a package's submodules, so
their own import warning (and only that) is let through."""

import pkgutil
import subprocess
import sys

import mjx_fable
from mjx_fable import _deprecated


def test_api_reference_builds_without_warnings(tmp_path):
    shims = [f"!mjx_fable\\.{old}$" for old in _deprecated.MOVED]
    quiet = [f"-Wignore:mjx_fable.{old} moved to:DeprecationWarning" for old in _deprecated.MOVED]
    p = subprocess.run([sys.executable, "-W", "error", *quiet, "-m", "pdoc", "mjx_fable", *shims, "-o", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    modules = [m.name for m in pkgutil.walk_packages(mjx_fable.__path__, "mjx_fable.")]
    documented = [m for m in modules if m.removeprefix("mjx_fable.") not in _deprecated.MOVED]
    assert {"mjx_fable.render", "mjx_fable.files", "mjx_fable.physics.mjx", "mjx_fable.study.reproduce"} <= set(documented)
    for name in documented:
        page = tmp_path.joinpath(*name.split(".")).with_suffix(".html")
        assert page.is_file() and page.stat().st_size > 1000, name
    for old in _deprecated.MOVED:
        assert not (tmp_path / "mjx_fable" / f"{old}.html").exists(), old
    assert "render_trace" in (tmp_path / "mjx_fable" / "render.html").read_text()
    assert "initial_state" in (tmp_path / "mjx_fable" / "physics.html").read_text()
