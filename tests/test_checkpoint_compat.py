"""A checkpoint of the previous release (format 2: a robust-task BDM-SNN run interrupted at
step 50 of 1100, written by that release) resumes to the trajectory an uninterrupted run of
its spec gives now, bit for bit; the columns that release did not record are filled as
:func:`snnctl.runs.checkpoint.upgrade_v2_trajectory` says, and its rows keep what it
recorded (its ``state`` columns: the state seen at each step)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from snnctl.runfiles import read_trajectory_csv
from snnctl.runs import session
from snnctl.runs.checkpoint import read_checkpoint

FIXTURE = Path(__file__).parent / "data" / "checkpoint_v2_robust.pt"
CUT = 50
"""The step the fixture's run was interrupted at."""


def test_a_format_2_checkpoint_resumes_to_the_uninterrupted_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(FIXTURE, run / "checkpoint.pt")
    ck = read_checkpoint(run)
    assert (ck.step, ck.spec.steps, ck.spec.plant_kind) == (CUT, 1100, "plate")
    quiet = session.Resumption(progress="none", plots=False)
    assert session.resume(run, quiet)["completed"] is True
    whole = session.run(dataclasses.replace(ck.spec, progress="none", plots=False),
                        tmp_path / "whole")
    assert whole["completed"] is True
    got = read_trajectory_csv(run / "trajectory.csv")
    want = read_trajectory_csv(tmp_path / "whole" / "trajectory.csv")
    assert list(got) == list(want)
    not_recorded = {"reward_x", "reward_y"}
    redefined = {"state_x", "state_y"}         # (format 2: the state seen, not decided on)
    for name in want:
        if name == "decision_us":
            continue
        np.testing.assert_array_equal(got[name][CUT:], want[name][CUT:], err_msg=name)
        if name in redefined:
            continue
        if name in not_recorded:
            assert np.isnan(got[name][:CUT]).all(), name
        elif name.startswith("obs_"):               # (the reset's observation: not recorded)
            assert np.isnan(got[name][0])
            np.testing.assert_array_equal(got[name][1:CUT], want[name][1:CUT], err_msg=name)
        else:
            np.testing.assert_array_equal(got[name][:CUT], want[name][:CUT], err_msg=name)
