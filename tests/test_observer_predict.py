"""observer_predict: the observer carried through a missing sample by the commands sent."""

import numpy as np
import pytest

from snnctl import protocol as pr
from snnctl.envs import PlantParams
from snnctl.hardware.emulator import EmulatorConfig, PlateEmulator
from snnctl.physics.observer import observer_init, observer_predict, observer_update

PLANT = PlantParams(init_pos_m=(0.04, -0.03), init_vel_m_s=(0.0, 0.0))


def _tilt_rad(k: int, est: np.ndarray) -> np.ndarray:
    """(1, 2) a command that makes the ball follow a moving set point (feedback on the
    estimate ``est``, (1, 2, 3)): it keeps moving and stays on the plate."""
    setpoint_m = 0.06 * np.sin([[0.1 * k, 0.08 * k + 1.0]])
    feedback = -0.8 * (est[:, :, 0] - setpoint_m) - 0.3 * est[:, :, 1]
    return np.clip(feedback, -0.05, 0.05)


@pytest.mark.parametrize("observer, ratio, worst_m", [("kalman", 0.25, 2e-3),
                                                      ("lowpass", 0.5, 5e-3)])
def test_prediction_through_a_gap_tracks_the_plate_from_the_commands_sent(observer, ratio,
                                                                          worst_m):
    """The emulated plate keeps moving under the commands while five samples are missing:
    the predicted position stays close to the true one, far closer than the last estimate
    held (the low-pass observer's lagging velocity predicts less well)."""
    params = PLANT.replace(observer=observer)
    emu = PlateEmulator(PLANT, EmulatorConfig(seed=3))
    state = observer_init(params, 1)
    pred_err, hold_err = [], []
    for k in range(300):
        cmd = _tilt_rad(k, state.est)
        wire = np.trunc(cmd[0] * pr.URAD_PER_RAD).astype(int)
        (line, _), = emu.receive(pr.encode_cmd(k, wire[0], wire[1]), now=float(k))
        pos = pr.parse_line(line, pr.TO_HOST)
        z = np.array([[pos.x_um, pos.y_um]]) / pr.UM_PER_M
        applied = wire[None] / pr.URAD_PER_RAD
        if k % 60 >= 55 and k > 60:  # a gap of five samples every 60
            if k % 60 == 55:
                held = state.est[0, :, 0].copy()
            state = observer_predict(state, applied, params)
            true = emu.state.pos_m[0]
            pred_err.append(np.abs(state.est[0, :, 0] - true).max())
            hold_err.append(np.abs(held - true).max())
        else:
            state = observer_update(state, z, applied, params)
    assert np.mean(hold_err) > 3e-3  # the ball did move during the gaps
    assert np.mean(pred_err) < ratio * np.mean(hold_err)
    assert np.max(pred_err) < worst_m


def test_kalman_prediction_is_the_update_without_an_innovation():
    """Batch first, plates independent; for the Kalman observer predicting equals updating with
    a measurement at the predicted position (one model); a plate without a first
    measurement keeps its empty estimate (its command still enters the delay line)."""
    params = PLANT.replace(delay_steps=2)
    rng = np.random.default_rng(0)
    state = observer_init(params, 3)
    for _ in range(10):
        state = observer_update(state, rng.normal(0, 0.02, (3, 2)),
                                rng.normal(0, 0.01, (3, 2)), params)
    state = state._replace(started=np.array([True, False, True]),
                           est=np.where(np.array([True, False, True])[:, None, None],
                                        state.est, 0.0))
    cmd = rng.normal(0, 0.01, (3, 2))
    predicted = observer_predict(state, cmd, params)
    assert predicted.est.shape == (3, 2, 3) and predicted.cmd_queue_rad.shape == (3, 2, 2)
    np.testing.assert_array_equal(predicted.est[1], state.est[1])
    np.testing.assert_array_equal(predicted.cmd_queue_rad[:, -1], cmd)
    np.testing.assert_array_equal(predicted.started, state.started)
    started = state._replace(started=np.ones(3, dtype=bool))
    updated = observer_update(started, predicted.est[..., 0], cmd, params)
    np.testing.assert_array_equal(updated.est[[0, 2]], predicted.est[[0, 2]])
    # One plate alone predicts as it does in the batch.
    alone = observer_predict(state._replace(est=state.est[2:], cmd_queue_rad=
                                            state.cmd_queue_rad[2:], started=state.started[2:]),
                             cmd[2:], params)
    np.testing.assert_array_equal(alone.est[0], predicted.est[2])
