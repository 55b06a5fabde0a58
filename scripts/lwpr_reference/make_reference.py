"""Reference data for tests/control/test_lwpr.py from the LWPR C library, via the generator lwpr_ref.c.

Reads the cross stream from tests/data/lwpr/cross.npz (X_stream/Y_stream order, X_test grid), runs the
compiled generator once per setting and writes trace_cross_{setting}.npz and snap_cross_{setting}.npz
in the layout of docs/lwpr.md ("Reference data"), plus, where the library is the modified one (its
lwpr_predict fills a weights buffer), `test_weights_final` (1681, num_rfs): the weights its Python
`predict` returns on the test grid after the last update (and `test_weights_at` after update
`weights_at_n` for the settings in WEIGHTS_AT). numpy only; build the generator first (README.md).

    python scripts/lwpr_reference/make_reference.py --exe /tmp/lwpr_ref --out /tmp/ref noD noD_cerebellum
    python scripts/lwpr_reference/make_reference.py --exe /tmp/lwpr_ref --check default
        # --check: compare with the files already in tests/control/data/lwpr instead of writing

Settings: everything not named is the library default (lwpr_init_model).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "lwpr"

SETTINGS = {
    # the three published-library settings already in tests/control/data/lwpr (for --check)
    "default": {},
    "lib_example": dict(init_D=50.0, init_alpha=250.0, w_gen=0.2),
    "fullD_meta": dict(init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=0, meta=1),
    # distance-metric learning off, as the paper's authors ran LWPR
    "noD": dict(update_D=0),
    "noD_cerebellum": dict(init_D=0.7, init_alpha=500.0, w_gen=0.6, add_threshold=0.95,
                           update_D=0, diag_only=1, meta=0),
}
# Also record the prediction weights after this update (`test_weights_at`, `weights_at_n`): an early
# model in which some fields are not yet trustworthy (2 of 4 here), so that their weights are 0.
WEIGHTS_AT = {"noD_cerebellum": 10}
CHECKPOINTS = [25, 50] + list(range(100, 501, 100)) + list(range(1000, 10001, 500))
SNAPSHOTS = [1, 2, 3, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]
DTYPES = {b"d": "<f8", b"q": "<i8", b"i": "<i4"}


def read_records(path):
    """The generator's output: {name: array}."""
    out = {}
    with open(path, "rb") as f:
        while head := f.read(4):
            name = f.read(int(np.frombuffer(head, "<u4")[0])).decode()
            dtype = np.dtype(DTYPES[f.read(1)])
            ndim = int(np.frombuffer(f.read(4), "<u4")[0])
            dims = tuple(int(d) for d in np.frombuffer(f.read(8 * ndim), "<u8"))
            count = int(np.prod(dims, dtype=np.int64))
            out[name] = np.frombuffer(f.read(count * dtype.itemsize), dtype).reshape(dims).copy()
    return out


def run(exe, cross, setting, snapshots=SNAPSHOTS, checkpoints=CHECKPOINTS):
    """(trace, snapshot) dicts of one setting."""
    X, Y, Xt = (np.ascontiguousarray(cross[k], "<f8") for k in ("X_stream", "Y_stream", "X_test"))
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "in.bin"), os.path.join(tmp, "out.bin")
        with open(src, "wb") as f:
            f.write(np.array([X.shape[1], X.shape[0], Xt.shape[0]], "<i4").tobytes())
            f.write(X.tobytes() + Y.tobytes() + Xt.tobytes())
        args = [f"{k}={v}" for k, v in SETTINGS[setting].items()]
        if setting in WEIGHTS_AT:
            args.append(f"weights_at={WEIGHTS_AT[setting]}")
        args += ["checkpoints=" + ",".join(map(str, checkpoints)),
                 "snapshots=" + ",".join(map(str, snapshots))]
        subprocess.run([exe, src, dst, *args], check=True)
        rec = read_records(dst)
    snap = {k: v for k, v in rec.items() if k.startswith("step")}
    trace = {k: v for k, v in rec.items() if not k.startswith("step")}
    return trace, snap


def nmse(pred, y):
    return float(np.mean((pred - y) ** 2) / np.var(y))


def check(trace, snap, setting):
    """Max differences against the files in tests/control/data/lwpr; returns True if every array of the files
    is there with its shape and dtype, num_rfs are equal and the float arrays agree to 1e-12."""
    with np.load(DATA / f"trace_cross_{setting}.npz") as f:
        ref_t = {k: f[k] for k in f.files}
    with np.load(DATA / f"snap_cross_{setting}.npz") as f:
        ref_s = {k: f[k] for k in f.files}
    ok = set(ref_t) <= set(trace) and all(
        trace[k].dtype == ref_t[k].dtype and trace[k].shape == ref_t[k].shape for k in ref_t)
    ok = ok and np.array_equal(trace["num_rfs"], ref_t["num_rfs"])
    print(f"{setting}: the file's keys, shapes, dtypes; num_rfs equal at every update: {ok}")
    if set(ref_t) - set(trace):
        print(f"  missing here: {sorted(set(ref_t) - set(trace))}")
    if set(trace) - set(ref_t):
        print(f"  not in the file (not compared): {sorted(set(trace) - set(ref_t))}")
    if not ok:
        return False
    for k in sorted(k for k in ref_t if ref_t[k].dtype.kind == "f"):
        d = float(np.max(np.abs(trace[k] - ref_t[k])))
        print(f"  {k}: max |diff| {d:.3g}  bitwise equal: {np.array_equal(trace[k], ref_t[k])}")
        ok &= d <= 1e-12
    same_keys = set(snap) == set(ref_s) and all(
        snap[k].shape == ref_s[k].shape and snap[k].dtype == ref_s[k].dtype for k in ref_s)
    worst = max(float(np.max(np.abs(snap[k] - ref_s[k]), initial=0.0)) for k in ref_s) if same_keys \
        else float("inf")
    print(f"  snapshots: same keys, shapes and dtypes {same_keys}, max |diff| {worst:.3g}")
    return bool(ok and same_keys and worst <= 1e-12)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("settings", nargs="+", choices=sorted(SETTINGS))
    p.add_argument("--exe", required=True, help="the compiled lwpr_ref")
    p.add_argument("--out", default=str(DATA), help="folder for the .npz files (default tests/control/data/lwpr)")
    p.add_argument("--check", action="store_true", help="compare with tests/control/data/lwpr, write nothing")
    p.add_argument("--snapshots", default=",".join(map(str, SNAPSHOTS)))
    a = p.parse_args(argv)
    with np.load(DATA / "cross.npz") as f:
        cross = {k: f[k] for k in f.files}
    snapshots = [int(s) for s in a.snapshots.split(",")]
    good = True
    for setting in a.settings:
        trace, snap = run(a.exe, cross, setting, snapshots)
        print(f"{setting}: final num_rfs {int(trace['num_rfs'][-1])}, "
              f"test nMSE {nmse(trace['test_pred'][-1], cross['Y_test']):.5f}")
        if a.check:
            good &= check(trace, snap, setting)
            continue
        out = pathlib.Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez(out / f"trace_cross_{setting}.npz", **trace)
        np.savez(out / f"snap_cross_{setting}.npz", **snap)
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
