"""The ceiling of each decision design: the best fixed policy of that design, found by search,
on the turbulent and the frictionless plate; prints it.

A per-axis decision design (the family of :mod:`snnctl.physics.decision`) is an encoder (the
Smith-predicted error and velocity of an axis to a discrete state), a set of actions and a
decoder (an action, in its state, to a tilt), and how long a decision holds its action. What a
learner of that design can reach at best is its best *fixed* policy: one action per state.
This script searches for it, per plate, and scores it as the metrics score a run: the true
ball position's error (not the touch screen's, whose 0.5 mm of noise would be a floor), its
standard deviation per axis over the last half of every run (σ, the mean of the axes'), the
RMS radial error, the fraction of the last half with both axes in the target, and falls per
run. Each plate of a run follows the same table on both axes; the command model (delay and
servo lag) is stepped with the commands sent, as ``task.predict_delay`` does; the decoder
reads the state of the decision and, for ``decoder=proportional``, the sliding variable of
every step, as :class:`~snnctl.tasks.plate.PlateTask` does.

The search (what a learner could find), per design and plate, on ``SEARCH`` runs (8 plates x
3000 steps, env seed 7): a grid over the design's constants (λ, gains, magnitudes: the
task config), each played with its reference table (the action that drives σ to 0, with the
nearest level or the gain of the row); then coordinate descent over the table of the best grid
point (every state, every other action, kept when σ falls; until a sweep changes nothing or
``--sweeps``). The result is scored on ``REPORT`` runs no search saw (16 plates x 5000 steps,
env seed 321). Besides the ceiling, the rows *random* (a uniformly random action at every
decision) and *constant* (the best table that takes the same action in every state) say how
much of the result is the network's choice: a design whose random or constant policy already
holds the ball leaves the work to its decoder.

References on the same ``REPORT`` runs: the continuous law tilt = -k (e + λ v) clipped to
0.1 rad on the predicted state (best of a grid), and LQR; PPO's figures (500k env steps) are
those of ``docs/results/learning-curves.md``.

    python benchmarks/design_ceiling.py                          # every design (about 40 min)
    python benchmarks/design_ceiling.py --designs proportional,robust --sweeps 1
    python benchmarks/design_ceiling.py --plates turbulent --designs levels

Designs (``--designs``): ``robust`` (today's ``task=robust``: sign of σ x 5 |σ| bins, graded
tilts, hold 3; and hold 1), ``graded`` (finer |σ| bins, the magnitude of each bin
min(k x its centre, 0.1 rad)), ``levels`` (16 σ bins, 11 tilt levels the same in every state:
a population-coded output's ceiling is at most this table's, see ``docs/results/design.md``),
``proportional`` (2 actions, toward - / +, of magnitude min(k |σ|, 0.1 rad) from the σ of
every step; holds 1 to 3), ``gains`` (4 actions: the direction and one of two gains, per
state).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from snnctl.baselines.classical import LQRController
from snnctl.cli.schemas import preset
from snnctl.envs import BallOnPlateVectorEnv
from snnctl.physics import decision as dp
from snnctl.physics.observer import command_model_init, command_model_step, predict_ahead
from snnctl.physics.params import PlantParams

PLATES = ("turbulent", "frictionless")
"""The plates (``conf/plant/<name>.yaml``)."""
PPO_SIGMA_MM = {"turbulent": 2.47, "frictionless": 0.325}
"""PPO's σ after 500k env steps (mean of 3 training seeds x 5 evaluation runs; the learning
curves' table), the figure a design's ceiling must reach."""
D_TARGET_M = 0.01
"""Half width of the target region (the metrics')."""
TILT_LIMIT_RAD = 0.1
"""Largest tilt of the graded and proportional decoders here (the plate's ``max_tilt_rad``)."""
ROBUST_EDGES_M = (0.002, 0.005, 0.01, 0.02)
"""``task=robust``'s |σ| bin edges."""
ROBUST_TILTS_RAD = (0.005, 0.015, 0.03, 0.05, 0.08)
"""``task=robust``'s graded tilts."""
FINE_EDGES_M = {5: (0.001, 0.002, 0.004, 0.008),
                9: (0.0005, 0.001, 0.0015, 0.002, 0.003, 0.004, 0.006, 0.008),
                16: (0.00025, 0.0005, 0.00075, 0.001, 0.00125, 0.0015, 0.00175, 0.002,
                     0.0025, 0.003, 0.0035, 0.004, 0.005, 0.006, 0.008)}
"""|σ| bin edges of the ``graded`` family by bins per sign (m): finer near σ = 0, where the
tilt of a gain of 10-20 rad/m is below the tilt limit."""
LEVEL_EDGES_M = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.008, 0.012)
"""|σ| bin edges of the ``levels`` design: 8 bins per sign, 16 states."""
LEVELS_RAD = (-0.08, -0.04, -0.02, -0.01, -0.005, 0.0, 0.005, 0.01, 0.02, 0.04, 0.08)
"""The 11 tilt levels of the ``levels`` design (rad)."""
LAMBDAS_S = (0.15, 0.2, 0.25, 0.3)
"""The grid of λ (s) of every family."""
GAINS_RAD_M = (6.0, 8.0, 10.0, 12.0, 16.0, 20.0)
"""The grid of gains k (rad/m) of every family."""
GAIN_PAIRS_RAD_M = ((4.0, 12.0), (6.0, 16.0), (4.0, 20.0), (8.0, 20.0))
"""The grid of (low, high) gain pairs of the ``gains`` design."""


@dataclass(frozen=True)
class Episodes:
    """A batch of closed-loop runs: ``plates`` plates of ``steps`` steps from env seed
    ``seed`` (plate i seeded ``seed + i``)."""

    plates: int
    steps: int
    seed: int


SEARCH = Episodes(plates=8, steps=3000, seed=7)
"""The runs a search compares candidates on."""
REPORT = Episodes(plates=16, steps=5000, seed=321)
"""The runs a result is scored on (no search saw them)."""


@dataclass(frozen=True)
class Score:
    """What a batch of runs gives, over the last half of each run (true position)."""

    sigma_mm: float
    """Error standard deviation per axis and plate, the mean over axes and plates (mm)."""
    sigma_x_mm: float
    sigma_y_mm: float
    rms_radial_mm: float
    """RMS of the radial error, the mean over plates (mm)."""
    in_target: float
    """Fraction of the last half with both axes in the target, the mean over plates."""
    falls: float
    """Balls that left the plate, per run."""

    def row(self) -> str:
        return (f"{self.sigma_mm:6.2f} {self.sigma_x_mm:6.2f} {self.sigma_y_mm:6.2f} "
                f"{self.rms_radial_mm:7.2f} {self.in_target:6.3f} {self.falls:6.2f}")


Law = Callable[[np.ndarray, np.ndarray, bool], np.ndarray]
"""A fixed policy: (predicted error (B, 2) m, predicted velocity (B, 2) m/s, a decision is
due) -> tilt (B, 2) rad."""


def closed_loop(law: Law, plant: PlantParams, ep: Episodes, hold: int) -> Score:
    """Run ``law`` on ``ep.plates`` plates; a decision every ``hold`` steps (the law keeps what
    it decided; it is called on every step with the Smith-predicted state)."""
    env = BallOnPlateVectorEnv(num_envs=ep.plates, max_episode_steps=None, params=plant)
    obs, info = env.reset(seed=ep.seed)
    amax, target = plant.max_tilt_rad, np.asarray(plant.target_m)
    commands = command_model_init(plant, ep.plates)
    err = np.zeros((ep.steps, ep.plates, 2))
    falls = 0.0
    for t in range(ep.steps):
        o = obs.astype(np.float64)
        p, v = predict_ahead(o[:, :2], o[:, 2:], commands, plant)
        cmd = np.clip(law(p - target, v, t % hold == 0) / amax, -1.0, 1.0)
        commands = command_model_step(commands, cmd * amax, plant)
        obs, _, term, _, info = env.step(cmd)
        err[t] = info["pos_m"] - target
        falls += float(term.sum())
    return _score(err, falls / ep.plates)


def _score(err: np.ndarray, falls: float) -> Score:
    half = err[err.shape[0] // 2:]
    std = half.std(axis=0)
    inside = (np.abs(half) <= D_TARGET_M).all(axis=2).mean(axis=0)
    rms = np.sqrt((half ** 2).sum(axis=2).mean(axis=0))
    return Score(sigma_mm=float(std.mean() * 1e3), sigma_x_mm=float(std[:, 0].mean() * 1e3),
                 sigma_y_mm=float(std[:, 1].mean() * 1e3), rms_radial_mm=float(rms.mean() * 1e3),
                 in_target=float(inside.mean()), falls=falls)


def lqr_score(plant: PlantParams, ep: Episodes) -> Score:
    """LQR (the project's baseline) on the measured state, on ``ep``."""
    env = BallOnPlateVectorEnv(num_envs=ep.plates, max_episode_steps=None, params=plant)
    ctl = LQRController(env.params, env.decision)
    ctl.reset(ep.plates)
    obs, info = env.reset(seed=ep.seed)
    err = np.zeros((ep.steps, ep.plates, 2))
    falls = 0.0
    for t in range(ep.steps):
        obs, _, term, _, info = env.step(ctl.predict(obs))
        err[t] = info["pos_m"] - np.asarray(plant.target_m)
        falls += float(term.sum())
    return _score(err, falls / ep.plates)


def linear_law(k: float, lam: float) -> Law:
    """The continuous reference: tilt = -k (e + lam v), clipped to the tilt limit."""
    return lambda e, v, decide: np.clip(-k * (e + lam * v), -TILT_LIMIT_RAD, TILT_LIMIT_RAD)


class TableLaw:
    """A fixed policy of a design: ``table[state]`` is the action of each state, decoded as
    :meth:`PlateTask.act <snnctl.tasks.plate.PlateTask.act>` does (the held action in the held
    state; the sliding variable of every step for ``proportional``). ``table=None``: a random
    action at every decision (seeded)."""

    def __init__(self, decision: dp.DecisionParams, table: np.ndarray | None, seed: int = 0):
        self.decision, self.table = decision, table
        self.rng = np.random.default_rng(seed)
        self.state: np.ndarray | None = None
        self.action: np.ndarray | None = None

    def __call__(self, e: np.ndarray, v: np.ndarray, decide: bool) -> np.ndarray:
        if decide or self.state is None:
            self.state = dp.discretise(e, v, self.decision)
            self.action = (self.rng.integers(0, self.decision.n_actions, self.state.shape)
                           if self.table is None else self.table[self.state])
        sigma = dp.sliding_variable(e, v, self.decision) if self.decision.needs_sigma else None
        tilt = dp.decode_action(self.action, self.state, self.decision, sigma)
        if self.decision.has_reflex:          # (the plates here have their target at 0)
            reflex = dp.reflex_tilt(e, v, self.decision)
            tilt = np.where(np.isfinite(reflex), reflex, tilt)
        return tilt


@dataclass(frozen=True)
class Candidate:
    """One point of a design's grid: its task config, hold and a label of its constants."""

    label: str
    decision: dp.DecisionParams
    hold: int


def sliding_task(lam: float, edges: Sequence[float], **decoder: object) -> dp.DecisionParams:
    """A decision problem of the sliding encoder (λ = ``lam``, bins ``edges``) with the
    decoder fields ``decoder``."""
    return dp.DecisionParams(encoder="sliding", sliding_lambda_s=lam,
                             sliding_edges_m=tuple(edges), predict_delay=True, **decoder)


def bin_centres_m(edges: Sequence[float]) -> np.ndarray:
    """A representative |σ| of each bin (m): the middle of an inner bin, the edge of the first
    and 1.5 x the last edge for the open last bin."""
    e = np.asarray(edges, dtype=np.float64)
    inner = (e[:-1] + e[1:]) / 2
    return np.concatenate([[e[0] / 2], inner, [1.5 * e[-1]]])


def reference_table(decision: dp.DecisionParams, gain_rad_m: float = 0.0) -> np.ndarray:
    """The table that drives σ to 0: for two actions :func:`~snnctl.physics.decision.
    correct_action`; for ``levels`` the level nearest to -gain x the bin's centre; for
    ``proportional`` with several gains the direction with the highest gain."""
    ns, nb = decision.n_states, len(decision.sliding_edges_m) + 1
    states = np.arange(ns)
    if decision.decoder == "levels":
        c = bin_centres_m(decision.sliding_edges_m)[states % nb]
        sigma = np.where(states < nb, -c, c)
        want = np.clip(-gain_rad_m * sigma, -TILT_LIMIT_RAD, TILT_LIMIT_RAD)
        return np.abs(np.asarray(decision.tilt_levels_rad)[None, :] - want[:, None]).argmin(1)
    if decision.n_actions == dp.N_ACTIONS:
        return dp.correct_action(states, decision)
    g = len(decision.tilt_gains_rad_m)
    return np.where(states < nb, 2 * g - 1, 0)


def descend(plant: PlantParams, cand: Candidate, table: np.ndarray, sweeps: int,
            log: Callable[[str], None]) -> tuple[np.ndarray, float]:
    """Coordinate descent over the table of ``cand`` on ``SEARCH``: every state, every other
    action, kept when σ falls. Returns the table and its σ (mm)."""
    best = closed_loop(TableLaw(cand.decision, table), plant, SEARCH, cand.hold).sigma_mm
    table = table.copy()
    for sweep in range(sweeps):
        changed = 0
        for s, a in itertools.product(range(cand.decision.n_states),
                                      range(cand.decision.n_actions)):
            if a == table[s]:
                continue
            trial = table.copy()
            trial[s] = a
            sc = closed_loop(TableLaw(cand.decision, trial), plant, SEARCH, cand.hold)
            if sc.falls == 0 and sc.sigma_mm < best:
                best, table, changed = sc.sigma_mm, trial, changed + 1
        log(f"    sweep {sweep + 1}: {changed} entries changed, sigma {best:.3f} mm, table "
            f"{table.tolist()}")
        if not changed:
            break
    return table, best


def grid(design: str) -> list[tuple[Candidate, float]]:
    """The grid of ``design``: (candidate, gain of its reference table)."""
    out: list[tuple[Candidate, float]] = []
    if design == "task":
        for name in ("robust_v1", "robust"):
            task = preset("task", name)
            out.append((Candidate(f"task={name} (hold {task.hold_steps})", task,
                                  task.hold_steps), float(task.tilt_gains_rad_m[-1])))
    elif design == "robust":
        for hold in (3, 1):
            out.append((Candidate(f"task=robust_v1, hold {hold}", preset(
                "task", "robust_v1").replace(hold_steps=hold), hold), 0.0))
        for lam, scale, hold in itertools.product(LAMBDAS_S, (0.5, 0.75, 1.0, 1.5), (3, 1)):
            tilts = tuple(min(scale * t, TILT_LIMIT_RAD) for t in ROBUST_TILTS_RAD)
            d = sliding_task(lam, ROBUST_EDGES_M, decoder="graded", tilt_bins_rad=tilts)
            out.append((Candidate(f"5 bins, lambda {lam}, tilts x{scale}, hold {hold}", d,
                                  hold), 0.0))
    elif design == "graded":
        for bins, lam, k, hold in itertools.product(FINE_EDGES_M, LAMBDAS_S, GAINS_RAD_M,
                                                    (1, 3)):
            edges = FINE_EDGES_M[bins]
            mags = tuple(float(m) for m in np.minimum(k * bin_centres_m(edges), TILT_LIMIT_RAD))
            d = sliding_task(lam, edges, decoder="graded", tilt_bins_rad=mags)
            out.append((Candidate(f"{bins} bins, lambda {lam}, tilt min({k:g}|centre|, 0.1), "
                                  f"hold {hold}", d, hold), 0.0))
    elif design == "levels":
        for lam, k, hold in itertools.product(LAMBDAS_S, GAINS_RAD_M, (1, 3)):
            d = sliding_task(lam, LEVEL_EDGES_M, decoder="levels", tilt_levels_rad=LEVELS_RAD)
            out.append((Candidate(f"16 states x 11 levels, lambda {lam}, from k {k:g}, "
                                  f"hold {hold}", d, hold), k))
    elif design == "proportional":
        for lam, k, hold in itertools.product(LAMBDAS_S, GAINS_RAD_M, (1, 2, 3)):
            d = sliding_task(lam, ROBUST_EDGES_M, decoder="proportional", tilt_gains_rad_m=(k,),
                             tilt_limit_rad=TILT_LIMIT_RAD)
            out.append((Candidate(f"min({k:g}|sigma|, 0.1), lambda {lam}, hold {hold}", d,
                                  hold), k))
    elif design == "gains":
        for lam, pair, hold in itertools.product(LAMBDAS_S, GAIN_PAIRS_RAD_M, (1, 3)):
            d = sliding_task(lam, ROBUST_EDGES_M, decoder="proportional", tilt_gains_rad_m=pair,
                             tilt_limit_rad=TILT_LIMIT_RAD)
            out.append((Candidate(f"gains {pair[0]:g}/{pair[1]:g}, lambda {lam}, hold {hold}",
                                  d, hold), pair[1]))
    else:
        raise ValueError(f"design={design!r} is unknown; allowed: {DESIGNS}")
    return out


DESIGNS = ("task", "robust", "graded", "levels", "proportional", "gains")


def constant_tables(decision: dp.DecisionParams) -> list[np.ndarray]:
    """Every table that takes the same action in every state."""
    return [np.full(decision.n_states, a) for a in range(decision.n_actions)]


def ceiling(design: str, plate: str, plant: PlantParams, sweeps: int, top: int,
            log: Callable[[str], None]) -> None:
    """Search ``design`` on ``plate`` and print its best points on ``REPORT``."""
    scored = []
    t0 = time.perf_counter()
    for cand, gain in grid(design):
        table = reference_table(cand.decision, gain)
        sc = closed_loop(TableLaw(cand.decision, table), plant, SEARCH, cand.hold)
        scored.append((sc.sigma_mm if sc.falls == 0 else np.inf, cand, table))
    scored.sort(key=lambda x: x[0])
    log(f"  {design}: {len(scored)} grid points in {time.perf_counter() - t0:.0f} s; best "
        f"{scored[0][0]:.3f} mm ({scored[0][1].label})")
    by_hold: dict[int, tuple] = {}
    for item in scored:                       # the best grid point of every hold, then the rest
        by_hold.setdefault(item[1].hold, item)
    picks = list(by_hold.values())[:top]
    for _, cand, table in picks:
        if sweeps:
            table, _ = descend(plant, cand, table, sweeps, log)
        rep = closed_loop(TableLaw(cand.decision, table), plant, REPORT, cand.hold)
        print(f"{design:<13} {plate:<12} {cand.label:<58} {rep.row()} "
              f"{rep.sigma_mm / PPO_SIGMA_MM[plate]:5.2f}  table {table.tolist()}", flush=True)
        honesty(design, plate, plant, cand)


def honesty(design: str, plate: str, plant: PlantParams, cand: Candidate) -> None:
    """The random policy of ``cand`` and its best constant table, on ``REPORT``."""
    rnd = closed_loop(TableLaw(cand.decision, None, seed=REPORT.seed), plant, REPORT, cand.hold)
    tables = constant_tables(cand.decision)
    trials = [closed_loop(TableLaw(cand.decision, t), plant, SEARCH, cand.hold) for t in tables]
    pick = min(range(len(tables)), key=lambda i: (trials[i].falls, trials[i].sigma_mm))
    const = closed_loop(TableLaw(cand.decision, tables[pick]), plant, REPORT, cand.hold)
    print(f"{'':<13} {'':<12} {'  random action per decision':<58} {rnd.row()}", flush=True)
    print(f"{'':<13} {'':<12} {'  best constant table: action ' + str(pick):<58} "
          f"{const.row()}", flush=True)


def references(plate: str, plant: PlantParams) -> None:
    """LQR and the best continuous law of the grid, on ``REPORT``."""
    points = list(itertools.product(GAINS_RAD_M, LAMBDAS_S))
    sigma = [closed_loop(linear_law(k, lam), plant, SEARCH, 1).sigma_mm for k, lam in points]
    k, lam = points[int(np.argmin(sigma))]
    rep = closed_loop(linear_law(k, lam), plant, REPORT, 1)
    print(f"{'continuous':<13} {plate:<12} {f'-{k:g}(e + {lam} v) to 0.1 rad, every step':<58} "
          f"{rep.row()} {rep.sigma_mm / PPO_SIGMA_MM[plate]:5.2f}", flush=True)
    lqr = lqr_score(plant, REPORT)
    print(f"{'lqr':<13} {plate:<12} {'the project baseline':<58} {lqr.row()} "
          f"{lqr.sigma_mm / PPO_SIGMA_MM[plate]:5.2f}", flush=True)
    print(f"{'ppo':<13} {plate:<12} {'500k env steps (learning curves)':<58} "
          f"{PPO_SIGMA_MM[plate]:6.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", default=",".join(DESIGNS),
                    help=f"comma-separated subset of {list(DESIGNS)}")
    ap.add_argument("--plates", default=",".join(PLATES),
                    help=f"comma-separated subset of {list(PLATES)}")
    ap.add_argument("--sweeps", type=int, default=2,
                    help="coordinate-descent sweeps over the table (0: the reference table)")
    ap.add_argument("--top", type=int, default=3,
                    help="grid points refined and reported per design (the best of each hold)")
    ap.add_argument("--no-references", action="store_true",
                    help="skip the continuous law and LQR")
    ap.add_argument("--quiet", action="store_true", help="no search progress on stderr")
    args = ap.parse_args(argv)

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    designs = args.designs.split(",")
    for d in designs:
        if d not in DESIGNS:
            ap.error(f"unknown design {d!r}; allowed: {list(DESIGNS)}")
    plates = args.plates.split(",")
    for p in plates:
        if p not in PLATES:
            ap.error(f"unknown plate {p!r}; allowed: {list(PLATES)}")
    print(f"search: {SEARCH.plates} plates x {SEARCH.steps} steps, seed {SEARCH.seed}; "
          f"report: {REPORT.plates} plates x {REPORT.steps} steps, seed {REPORT.seed}; last "
          f"half; true position")
    print(f"{'design':<13} {'plate':<12} {'constants':<58} {'σ mm':>6} {'σx':>6} {'σy':>6} "
          f"{'RMS mm':>7} {'in tgt':>6} {'falls':>6} {'/PPO':>5}")
    for plate in plates:
        plant = preset("plant", plate)
        if not args.no_references:
            references(plate, plant)
        for design in designs:
            ceiling(design, plate, plant, args.sweeps, args.top, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
