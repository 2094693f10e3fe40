"""`wmr compare`: runs side by side, as a table and a figure, from the folders runs leave."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import WmrRunner

#: a circle with a 12.6 s loop: 30 s hold two whole loops
FAST_CIRCLE = ("--trajectory", "circle", "--traj-param", "omega=0.5", "--duration-s", "30", "--settle-s", "10")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import subprocess

    from conftest import wmr_command

    base = tmp_path_factory.mktemp("cmp")
    for ctrl in ("dob", "kanayama"):
        done = subprocess.run(
            wmr_command("experiment", *FAST_CIRCLE, "--controller", ctrl, "--out", f"campaign/{ctrl}", "-q"),
            cwd=base, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
    return base / "campaign"


def test_compare_tables_and_draws_two_runs(two_runs: Path, wmr: WmrRunner, tmp_path: Path) -> None:
    out = tmp_path / "compare.png"
    done = wmr("compare", str(two_runs / "dob"), str(two_runs / "kanayama"), "--out", str(out))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].split()[:3] == ["run", "steady", "RMS"] and lines[-1] == f"wrote {out}"
    rows = {ln.split()[0]: ln for ln in lines[1:3]}
    assert set(rows) == {"dob", "kanayama"} and "(dob circle)" in rows["dob"]
    for name in ("dob", "kanayama"):
        m = json.loads((two_runs / name / "metrics.json").read_text())
        loops = [f"{1000 * r['rms_error_m']:.2f}" for r in m["per_loop"]]
        assert len(loops) == 2 and rows[name].split()[-2:] == loops  # the per-loop figures, in mm
        assert f"{1000 * m['steady_rms_error_m']:.2f}" in rows[name]
    # The figure: both runs' colours are drawn (C0 blue, C1 orange) on a white page.
    from PIL import Image

    with Image.open(out) as im:
        px = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    for rgb in ((31, 119, 180), (255, 127, 14)):
        assert (np.abs(px - rgb).sum(axis=1) < 30).sum() > 500, rgb


def test_a_folder_of_runs_stands_for_its_runs(two_runs: Path, wmr: WmrRunner) -> None:
    done = wmr("compare", str(two_runs))
    assert done.returncode == 0, done.stderr
    assert [ln.split()[0] for ln in done.stdout.splitlines()[1:]] == ["dob", "kanayama"]


def test_bad_folders_are_named(two_runs: Path, wmr: WmrRunner, tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    broken = tmp_path / "broken"
    shutil.copytree(two_runs / "dob", broken)
    (broken / "timeseries.csv").write_text("a,b\n1,2\n")
    for args, needle in [
        ([str(tmp_path / "nope"), str(two_runs / "dob")], "nope: no such folder"),
        ([str(tmp_path / "empty"), str(two_runs / "dob")], "empty: not a run folder"),
        ([str(two_runs / "dob")], "compare needs two runs or more, found 1"),
        ([str(broken), str(two_runs / "dob")], "timeseries.csv: no t and e_norm columns"),
    ]:
        done = wmr("compare", *args)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        err = done.stderr.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (needle, err)
