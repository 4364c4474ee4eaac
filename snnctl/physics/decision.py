"""The paper's per-axis decision problem: discrete states, two actions, the shaped reward.

Used by the spiking controller (its input encoding and reward) and by the envs (``info``).

Regions by the error e = position - target, per axis::

    far-  | near- | target | near+ | far+
         -d_near -d_target  d_target  d_near

Outside the target each region splits by direction: *toward* the target (e*v < 0 and
|v| > ``vel_deadband_m_s``) or *away* (otherwise). With ``state_space=10`` the target region
splits by the sign of the velocity (moving toward - or toward +), so that a two-action policy
can oppose the motion inside the target. State indices (9 states)::

    0 far-/toward  1 far-/away  2 near-/toward  3 near-/away  4 target
    5 near+/toward 6 near+/away 7 far+/toward   8 far+/away

(10 states: 4 target/moving-, 5 target/moving+ (v >= 0), and the positive side shifts to 6..9.)

Reward (per axis, per step; :func:`axis_reward`): +``reward_target`` in the target region;
outside it +``reward_toward`` when |e| decreased, -``penalty_away_near`` / -``penalty_away_far``
when it did not; with ``progress_margin_m`` > 0, a step whose |e| changed by at most the margin
(position noise, a ball at rest) earns ``reward_still`` instead; with ``brake_decel_m_s2`` > 0 a
step closer at a speed v = (|e_prev| - |e|) / ``brake_step_s`` from which the ball cannot stop
before the target (v^2 > 2 * brake_decel_m_s2 * (|e| - d_target)) earns -``penalty_overspeed``
instead of +``reward_toward``; -``penalty_fail`` when the ball leaves the movement space.

Actions: 0 accelerates the ball toward -, 1 toward +. The tilt magnitude per region is the
decoder setting ``tilt_target_rad``, ``tilt_near_rad``, ``tilt_far_rad``.

The family (``encoder``, ``decoder``, ``reward``; ``task=paper`` is the above, the default):

* ``encoder="sliding"``: the sign of the sliding variable sigma = e + ``sliding_lambda_s`` * v
  times the bin of |sigma| (``sliding_edges_m``): 2 * (len(edges) + 1) states; state
  ``b`` (0..nb-1) has sigma < 0 in bin b, state ``nb + b`` sigma >= 0. sigma = 0 is the
  surface on which the ball slides into the target, e decaying as exp(-t / lambda).
* ``decoder="graded"`` (with ``sliding``): 2 actions, tilt magnitude ``tilt_bins_rad[b]``
  by the |sigma| bin; ``decoder="levels"``: N actions, action a tilts ``tilt_levels_rad[a]``
  in every state; ``decoder="sign"``: the paper's 2 actions and magnitudes by region;
  ``decoder="proportional"`` (with ``sliding``): 2 actions per gain g of ``tilt_gains_rad_m``,
  toward - or +, of magnitude min(g |sigma|, ``tilt_limit_rad``) with sigma the continuous
  sliding variable of the state the tilt is sent in (the graded decoder with bins of zero
  width: the network picks the direction, the decoder the size).
* ``reward="potential"``: F = gamma * Phi(s') - Phi(s) with Phi = -|e + ``potential_lambda_s``
  * v| / ``potential_scale_m`` (a function of the continuous (e, v), Ng, Harada & Russell
  1999: it keeps the optimal policies), clipped to +-``potential_clip``, Phi(terminal) = 0,
  gamma the critic's; -``penalty_fail`` added when the ball leaves the plate. No reward holds
  a state->action table or a controller's output.
* ``predict_delay``: the controller encodes (and rewards) the observer's state predicted
  forward to when its new command takes effect (a Smith predictor over the command delay and
  the servo lag, :func:`snnctl.physics.observer.predict_ahead`).
* ``potential_lead_steps`` n: the potential of the reward is that of the state predicted n
  control periods further (the newest command held), so that a decision's own command,
  which moves the ball only from the period after it takes effect, reaches the reward of a
  one-step hold.
* ``hold_steps`` k: a decision holds its action for k control steps; the rewards of the hold
  are summed, discounted per step (semi-MDP credit).
* ``reflex_edge_m`` > 0: a protective reflex, fixed and not learned (a brainstem pathway
  beside the basal ganglia): while the stopping point of an axis, p + v|v| / (2
  ``reflex_decel_m_s2``) from the (predicted) position p and velocity v, lies beyond
  ``reflex_edge_m`` from the plate centre, the axis is tilted by ``reflex_tilt_rad`` toward
  the centre instead of by its network's action (:func:`reflex_tilt`); the controller
  counts every override and credits no decision that was overridden.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

STATE_SPACES = (9, 10)
N_ACTIONS = 2
"""Actions of the paper's decoder (and of ``graded``)."""
ENCODERS = ("regions", "sliding")
DECODERS = ("sign", "graded", "levels", "proportional")
REWARDS = ("paper", "potential")

# Region codes (internal).
FAR_NEG, NEAR_NEG, TARGET, NEAR_POS, FAR_POS = range(5)


MAX_LEAD_STEPS = 10
"""Largest ``potential_lead_steps`` (control periods)."""

MAX_BINS = 64
"""Most entries of ``sliding_edges_m``, ``tilt_bins_rad`` and ``tilt_levels_rad``: the states
and actions they make size the network (its weight matrices are allocated up front)."""


@dataclass(frozen=True)
class DecisionParams:
    """Thresholds, rewards and decoder magnitudes of the per-axis decision problem."""

    state_space: int = 9
    """9: the paper's states; 10: the target region also split by direction."""
    d_target_m: float = 0.01
    """Half width of the target region (|e| <= d_target)."""
    d_near_m: float = 0.04
    """Outer bound of the near regions (d_target < |e| <= d_near)."""
    vel_deadband_m_s: float = 0.005
    """|v| at or below this counts as *away* (not approaching), so noise does not flip it."""
    reward_target: float = 1.0
    """Reward while the ball is in the target region."""
    reward_toward: float = 0.5
    """Reward outside the target when |e| decreased over the step."""
    penalty_away_near: float = 0.5
    """Penalty (subtracted) in a near region when |e| did not decrease."""
    penalty_away_far: float = 1.0
    """Penalty (subtracted) in a far region when |e| did not decrease."""
    penalty_fail: float = 5.0
    """Penalty (subtracted) when the ball leaves the movement space."""
    progress_margin_m: float = 0.0
    """Outside the target, a step whose |e| changed by at most this (m) counts as *still*
    and earns ``reward_still`` instead of the toward reward / away penalty (0: off, the
    paper's table: every step is either closer or not). About the per-step noise of the
    measured error, it keeps position noise out of the reward."""
    reward_still: float = 0.0
    """Reward of a *still* step (see ``progress_margin_m``)."""
    brake_decel_m_s2: float = 0.0
    """Braking term (0: off). Outside the target, a step that brought the ball closer at an
    approach speed v = (|e_prev| - |e|) / ``brake_step_s`` from which it cannot stop before
    the target with this deceleration (v^2 > 2 * brake_decel * (|e| - d_target)) earns
    -``penalty_overspeed`` instead of +``reward_toward``: braking while approaching is
    rewarded at once rather than only through later overshoot penalties."""
    brake_step_s: float = 0.02
    """Time between the two errors the reward compares (s): the control period
    (``PlantParams.control_period_s``, 0.02 s by default)."""
    penalty_overspeed: float = 0.5
    """Penalty (subtracted) of an approach too fast to stop (see ``brake_decel_m_s2``)."""
    tilt_target_rad: float = 0.003
    """Decoder: tilt magnitude of an action taken in the target region."""
    tilt_near_rad: float = 0.006
    """Decoder: tilt magnitude of an action taken in a near region."""
    tilt_far_rad: float = 0.015
    """Decoder: tilt magnitude of an action taken in a far region."""
    # --- the family beyond the paper (see the module docstring) --------------------------
    encoder: str = "regions"
    """"regions": the paper's states (``state_space``); "sliding": sign x bin of sigma."""
    sliding_lambda_s: float = 0.3
    """lambda of sigma = e + lambda * v (s): the e-folding time of the sliding motion."""
    sliding_edges_m: tuple[float, ...] = (0.002, 0.005, 0.01, 0.02)
    """Increasing edges of the |sigma| bins (m): len + 1 bins per sign."""
    decoder: str = "sign"
    """"sign": the paper's (by region); "graded": by |sigma| bin; "levels": N fixed tilts."""
    tilt_bins_rad: tuple[float, ...] = (0.005, 0.015, 0.03, 0.05, 0.08)
    """"graded": tilt magnitude of each |sigma| bin (one per bin)."""
    tilt_levels_rad: tuple[float, ...] = (-0.03, -0.01, 0.01, 0.03)
    """"levels": the tilt of each action (rad, increasing)."""
    tilt_gains_rad_m: tuple[float, ...] = (12.0,)
    """"proportional": the gains g (rad/m, increasing, > 0) of the tilt magnitude
    min(g |sigma|, ``tilt_limit_rad``); 2 actions per gain (see :func:`decode_action`)."""
    tilt_limit_rad: float = 0.1
    """"proportional": the largest tilt magnitude (rad; at most the plate's
    ``max_tilt_rad``)."""
    reward: str = "paper"
    """"paper": the shaped table above; "potential": F = gamma Phi(s') - Phi(s)."""
    potential_lambda_s: float = 0.3
    """lambda of Phi = -|e + lambda * v| / scale (s)."""
    potential_scale_m: float = 0.002
    """scale of Phi (m): Phi changes by 1 when |e + lambda v| changes by this."""
    potential_clip: float = 1.0
    """Bound of |F| per step (0: none)."""
    predict_delay: bool = False
    """Encode the observer's state predicted to when the new command takes effect."""
    hold_steps: int = 1
    """Control steps a decision holds its action (>= 1)."""
    reflex_edge_m: float = 0.0
    """Protective reflex (0: off): an axis whose stopping point, p + v|v| / (2
    ``reflex_decel_m_s2``), lies beyond this distance from the plate centre (m) is tilted by
    ``reflex_tilt_rad`` toward the centre, overriding its network (:func:`reflex_tilt`)."""
    reflex_decel_m_s2: float = 0.35
    """The deceleration the reflex assumes when it predicts where the ball stops (m/s^2;
    about half what its tilt gives, to leave room for the delay and the servo)."""
    reflex_tilt_rad: float = 0.1
    """The reflex's restoring tilt magnitude (rad; at most the plate's ``max_tilt_rad``)."""
    potential_lead_steps: int = 0
    """Control periods the potential's state is predicted beyond the state's (the newest
    command held; needs ``predict_delay``): 1 lets the command of a decision reach the
    predicted velocity, and so the reward, of its own step (0: the state's prediction)."""

    def __post_init__(self) -> None:
        if self.state_space not in STATE_SPACES:
            raise ValueError(f"state_space={self.state_space!r} is not allowed; "
                             f"allowed: {STATE_SPACES}")
        for name, allowed in (("encoder", ENCODERS), ("decoder", DECODERS),
                              ("reward", REWARDS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not allowed; "
                                 f"allowed: {allowed}")
        for name in ("sliding_edges_m", "tilt_bins_rad", "tilt_levels_rad", "tilt_gains_rad_m"):
            v = getattr(self, name)
            try:
                vals = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"{name}={v!r} must be a list of numbers") from None
            if not vals or not all(np.isfinite(vals)) or len(vals) > MAX_BINS:
                raise ValueError(f"{name}={v!r} must be a non-empty list of at most "
                                 f"{MAX_BINS} finite numbers")
            object.__setattr__(self, name, vals)
        if not isinstance(self.predict_delay, bool):
            raise ValueError(f"predict_delay={self.predict_delay!r} must be a bool")
        if not isinstance(self.hold_steps, int) or isinstance(self.hold_steps, bool) \
                or self.hold_steps < 1:
            raise ValueError(f"hold_steps={self.hold_steps!r} must be an integer >= 1")
        lead = self.potential_lead_steps
        if not isinstance(lead, int) or isinstance(lead, bool) or not 0 <= lead <= MAX_LEAD_STEPS:
            raise ValueError(f"potential_lead_steps={lead!r} must be an integer in "
                             f"[0, {MAX_LEAD_STEPS}]")
        if lead and not self.predict_delay:
            raise ValueError(f"potential_lead_steps={lead!r} predicts beyond the Smith "
                             f"predictor's state: it needs predict_delay=true")
        skip = {"state_space", "encoder", "decoder", "reward", "sliding_edges_m",
                "tilt_bins_rad", "tilt_levels_rad", "tilt_gains_rad_m", "predict_delay",
                "hold_steps", "potential_lead_steps"}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name not in skip and (not isinstance(v, (int, float)) or v < 0
                                       or not np.isfinite(v)):
                raise ValueError(f"{f.name}={v!r} must be a finite number >= 0")
        edges = np.asarray(self.sliding_edges_m)
        if edges[0] <= 0 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"sliding_edges_m={self.sliding_edges_m!r} must be > 0 and "
                             f"strictly increasing (an empty bin otherwise)")
        if self.decoder == "sign" and self.encoder != "regions":
            raise ValueError(f"decoder='sign' (magnitude by region) needs encoder='regions'; "
                             f"got encoder={self.encoder!r} (use decoder='graded' or 'levels')")
        if self.decoder == "graded" and self.encoder != "sliding":
            raise ValueError(f"decoder='graded' needs encoder='sliding' (its bins); got "
                             f"encoder={self.encoder!r}")
        if self.decoder == "graded" and len(self.tilt_bins_rad) != len(edges) + 1:
            raise ValueError(f"tilt_bins_rad={self.tilt_bins_rad!r} needs one tilt per |sigma| "
                             f"bin: {len(edges) + 1} for sliding_edges_m={self.sliding_edges_m!r}")
        if self.decoder == "proportional" and self.encoder != "sliding":
            raise ValueError(f"decoder='proportional' needs encoder='sliding' (its sigma); got "
                             f"encoder={self.encoder!r}")
        gains = np.asarray(self.tilt_gains_rad_m)
        if gains[0] <= 0 or np.any(np.diff(gains) <= 0):
            raise ValueError(f"tilt_gains_rad_m={self.tilt_gains_rad_m!r} must be > 0 and "
                             f"strictly increasing (one pair of actions per gain)")
        if min(self.tilt_bins_rad) < 0:
            raise ValueError(f"tilt_bins_rad={self.tilt_bins_rad!r} are magnitudes (>= 0)")
        levels = np.asarray(self.tilt_levels_rad)
        if len(levels) < 2 or np.any(np.diff(levels) <= 0):
            raise ValueError(f"tilt_levels_rad={self.tilt_levels_rad!r} needs >= 2 strictly "
                             f"increasing tilts (one per action)")
        if self.reflex_edge_m > 0 and (self.reflex_decel_m_s2 <= 0 or self.reflex_tilt_rad <= 0):
            raise ValueError(f"the reflex (reflex_edge_m={self.reflex_edge_m!r}) needs "
                             f"reflex_decel_m_s2 > 0 and reflex_tilt_rad > 0; got "
                             f"{self.reflex_decel_m_s2!r}, {self.reflex_tilt_rad!r}")
        if self.brake_step_s <= 0:
            raise ValueError(f"brake_step_s={self.brake_step_s!r} must be > 0")
        if not 0 < self.d_target_m < self.d_near_m:
            raise ValueError(f"need 0 < d_target_m < d_near_m; got d_target_m="
                             f"{self.d_target_m!r}, d_near_m={self.d_near_m!r}")

    @property
    def n_states(self) -> int:
        """States per axis."""
        if self.encoder == "sliding":
            return 2 * (len(self.sliding_edges_m) + 1)
        return self.state_space

    @property
    def n_actions(self) -> int:
        """Actions per axis."""
        if self.decoder == "levels":
            return len(self.tilt_levels_rad)
        if self.decoder == "proportional":
            return N_ACTIONS * len(self.tilt_gains_rad_m)
        return N_ACTIONS

    @property
    def needs_sigma(self) -> bool:
        """The decoder reads the continuous sliding variable, not only the state."""
        return self.decoder == "proportional"

    @property
    def has_reflex(self) -> bool:
        """The protective reflex is on (``reflex_edge_m`` > 0)."""
        return self.reflex_edge_m > 0

    def check_tilts(self, max_tilt_rad: float) -> None:
        """Raise ``ValueError`` naming a decoder (or reflex) tilt beyond the plate's
        ``max_tilt_rad``."""
        fields = {"sign": ("tilt_target_rad", "tilt_near_rad", "tilt_far_rad"),
                  "graded": ("tilt_bins_rad",), "levels": ("tilt_levels_rad",),
                  "proportional": ("tilt_limit_rad",)}
        names = fields[self.decoder] + (("reflex_tilt_rad",) if self.has_reflex else ())
        for name in names:
            v = np.abs(np.asarray(getattr(self, name), dtype=np.float64))
            if np.any(v > max_tilt_rad):
                raise ValueError(f"{name}={getattr(self, name)!r} exceeds the plate's "
                                 f"max_tilt_rad={max_tilt_rad!r}")

    def replace(self, **changes) -> DecisionParams:
        return dataclasses.replace(self, **changes)


class _Tables(NamedTuple):
    """Lookup tables of one DecisionParams (see :func:`_tables`)."""

    e_thr: np.ndarray
    """(4,) ``searchsorted(e_thr, e)`` (side "left": how many are < e) is the region: the
    adjacent doubles below -d_near and -d_target (< e means >= -d), then d_target, d_near."""
    v_thr: np.ndarray
    """(3,) ``searchsorted(v_thr, v)`` is the velocity bin: 0 v < -deadband, 1 -deadband <=
    v < 0, 2 0 <= v <= deadband, 3 v > deadband."""
    state: np.ndarray
    """(20,) state of (region, velocity bin) at index region * 4 + bin."""
    region: np.ndarray
    """(n_states,) region of each state (encoder "regions"; -1 for "sliding")."""
    tilt: np.ndarray
    """(n_states, n_actions) the decoder's tilt of each action in each state (rad); for
    "proportional" the signed gain of each action (rad/m: toward + is > 0)."""
    edges: np.ndarray
    """(len(sliding_edges_m),) the |sigma| bin edges."""
    reward_closer: np.ndarray
    """(5,) :func:`axis_reward` by region when |e| decreased: +reward_target in the target,
    +reward_toward elsewhere."""
    reward_not_closer: np.ndarray
    """(5,) by region when |e| did not decrease: +reward_target in the target,
    -penalty_away_near / -penalty_away_far elsewhere."""


V_BINS = 4
"""Velocity bins of :class:`_Tables` (fast -, slow -, slow +, fast +)."""

TABLES_CACHE_SIZE = 16
"""Parameter sets whose tables :func:`_tables` keeps (a run has a few: the env's and the
controller's are distinct objects, so a one-entry cache rebuilt them on every other call)."""

_TABLES: dict[int, tuple[DecisionParams, _Tables]] = {}
"""The cache of :func:`_tables`, by ``id(params)`` (the entry holds ``params``, so the id is
not reused while it is cached)."""


def _tables(params: DecisionParams) -> _Tables:
    """The lookup tables of ``params`` (cached by identity: a decision of a small batch then
    costs a few NumPy operations, each about a microsecond)."""
    hit = _TABLES.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    ns = params.state_space
    first = np.array([0, 2, 4, 5, 7]) if ns == 9 else np.array([0, 2, 4, 6, 8])
    state = np.zeros(5 * V_BINS, dtype=np.int64)
    for reg in range(5):
        for vbin in range(V_BINS):
            if reg == TARGET:         # 10 states: split by the sign of v (v >= 0: bins 2, 3)
                off = 0 if ns == 9 else int(vbin >= 2)
            elif reg < TARGET:        # e < 0: toward the target is v > deadband
                off = int(vbin != 3)
            else:                     # e > 0: toward is v < -deadband
                off = int(vbin != 0)
            state[reg * V_BINS + vbin] = first[reg] + off
    region_of = np.zeros(ns, dtype=np.int64)
    for reg in range(5):
        region_of[first[reg]:first[reg] + (1 if reg == TARGET and ns == 9 else 2)] = reg
    n = params.n_states
    if params.encoder == "sliding":
        region_of = np.full(n, -1, dtype=np.int64)
    if params.decoder == "levels":
        tilt = np.broadcast_to(np.asarray(params.tilt_levels_rad), (n, params.n_actions))
    elif params.decoder == "proportional":
        tilt = np.broadcast_to(action_gains_rad_m(params), (n, params.n_actions))
    else:
        if params.decoder == "graded":
            nb = len(params.sliding_edges_m) + 1
            mag = np.asarray(params.tilt_bins_rad)[np.arange(n) % nb]
        else:
            mags = np.array([params.tilt_far_rad, params.tilt_near_rad, params.tilt_target_rad,
                             params.tilt_near_rad, params.tilt_far_rad])
            mag = mags[region_of]
        tilt = np.stack([-mag, mag], axis=1)
    below = -np.inf
    tables = _Tables(
        e_thr=np.array([np.nextafter(-params.d_near_m, below),
                        np.nextafter(-params.d_target_m, below),
                        params.d_target_m, params.d_near_m]),
        v_thr=np.array([np.nextafter(-params.vel_deadband_m_s, below), np.nextafter(0.0, below),
                        params.vel_deadband_m_s]),
        state=state, region=region_of, tilt=np.ascontiguousarray(tilt, dtype=np.float64),
        edges=np.asarray(params.sliding_edges_m, dtype=np.float64),
        reward_closer=np.where(np.arange(5) == TARGET, params.reward_target,
                               params.reward_toward),
        reward_not_closer=np.array([-params.penalty_away_far, -params.penalty_away_near,
                                    params.reward_target, -params.penalty_away_near,
                                    -params.penalty_away_far]))
    if len(_TABLES) >= TABLES_CACHE_SIZE:
        _TABLES.clear()
    _TABLES[id(params)] = (params, tables)
    return tables


SEARCH_MAX_SIZE = 64
"""Arrays up to this size are binned by ``searchsorted``; larger ones by one comparison per
threshold (a binary search per element costs ~15x more than a comparison pass on large
arrays); both give the same bins."""


def _count_below(thresholds: np.ndarray, x: np.ndarray) -> np.ndarray:
    """How many of the sorted ``thresholds`` are < each ``x`` (``searchsorted``, side "left";
    NaN counts all of them), int64, the shape of ``x``."""
    x = np.asarray(x, dtype=np.float64)
    if x.size <= SEARCH_MAX_SIZE:
        return thresholds.searchsorted(x)
    at_or_above = (x <= thresholds[0]).astype(np.int64)
    for t in thresholds[1:]:
        at_or_above += x <= t
    return len(thresholds) - at_or_above


def region(error_m: np.ndarray, params: DecisionParams) -> np.ndarray:
    """Region code (FAR_NEG .. FAR_POS) of each finite error, same shape as ``error_m``
    (int64): far- below -d_near, near- below -d_target, the target up to +-d_target
    inclusive, near+ up to d_near inclusive, far+ beyond."""
    return _count_below(_tables(params).e_thr, error_m)


def discretise(error_m: np.ndarray, vel_m_s: np.ndarray, params: DecisionParams) -> np.ndarray:
    """Discrete state index of each (finite) (error, velocity) pair, any shape (int64).

    ``regions``: outside the target the state is *toward* when the ball moves to the target
    faster than the dead band (e * v < 0 and |v| > ``vel_deadband_m_s``), else *away*; in the
    10-state target it is the sign of v (v >= 0: moving +). Computed as a table lookup by
    (region, velocity bin), two threshold counts (:func:`_count_below`). ``sliding``: the bin
    b of |e + lambda v| among ``sliding_edges_m`` (a value on an edge falls in the lower
    bin), b for a negative sigma, nb + b otherwise."""
    t = _tables(params)
    if params.encoder == "sliding":
        sigma = sliding_variable(error_m, vel_m_s, params)
        b = _count_below(t.edges, np.abs(sigma))
        return np.where(sigma < 0, b, b + (len(t.edges) + 1))
    vbin = _count_below(t.v_thr, vel_m_s)
    return t.state[region(error_m, params) * V_BINS + vbin]


def state_region(state: np.ndarray, params: DecisionParams) -> np.ndarray:
    """Region code of each discrete state index."""
    return _tables(params).region[np.asarray(state)]


def axis_reward(prev_error_m: np.ndarray, error_m: np.ndarray, failed: np.ndarray,
                params: DecisionParams) -> np.ndarray:
    """Shaped per-axis reward of one step, same shape as ``error_m``.

    +reward_target in the target region; otherwise +reward_toward if |e| decreased, else
    -penalty_away_near / -penalty_away_far by region; with ``progress_margin_m`` > 0 a step
    whose |e| changed by at most the margin earns ``reward_still`` instead; with
    ``brake_decel_m_s2`` > 0 an approach too fast to stop before the target earns
    -penalty_overspeed instead of +reward_toward; -penalty_fail
    where ``failed`` (broadcast against ``error_m``).
    """
    e = np.asarray(error_m, dtype=np.float64)
    t = _tables(params)
    reg = _count_below(t.e_thr, e)
    abs_e = np.abs(e)
    change = abs_e - np.abs(np.asarray(prev_error_m, dtype=np.float64))
    closer = change < 0
    r = np.where(closer, t.reward_closer[reg], t.reward_not_closer[reg])
    if params.brake_decel_m_s2 > 0:
        speed_m_s = -change / params.brake_step_s
        margin_m = np.maximum(abs_e - params.d_target_m, 0.0)
        overspeed = (closer & (reg != TARGET)
                     & (speed_m_s ** 2 > 2.0 * params.brake_decel_m_s2 * margin_m))
        r = np.where(overspeed, -params.penalty_overspeed, r)
    if params.progress_margin_m > 0:
        still = (np.abs(change) <= params.progress_margin_m) & (reg != TARGET)
        r = np.where(still, params.reward_still, r)
    out = np.where(failed, -params.penalty_fail, r)
    if out.shape != e.shape:
        raise ValueError(f"failed has shape {np.shape(failed)}, which does not broadcast to "
                         f"error_m's {e.shape}")
    return out


def decode_action(action: np.ndarray, state: np.ndarray, params: DecisionParams,
                  sigma_m: np.ndarray | None = None) -> np.ndarray:
    """Tilt command (rad) of each discrete action in its state, the shape of ``action``.

    ``sign`` and ``graded`` tilt toward - for action 0 and toward + for action 1, by region /
    by |sigma| bin (the decoder's table); ``levels`` tilts ``tilt_levels_rad[action]``;
    ``proportional`` (G gains g_0 < ... < g_{G-1}) tilts toward - with the gain
    g_{G-1-a} for action a < G and toward + with g_{a-G} for a >= G, by
    min(g * |sigma_m|, ``tilt_limit_rad``): ``sigma_m`` (m, the shape of ``action``) is the
    continuous sliding variable of the state the tilt is sent in, and is needed only there
    (``ValueError`` without it)."""
    t = _tables(params)
    if not params.needs_sigma:
        return t.tilt[state, action]
    if sigma_m is None:
        raise ValueError("decoder='proportional' needs sigma_m, the continuous sliding "
                         "variable of each state")
    gain = t.tilt[state, action]
    mag = np.minimum(np.abs(gain) * np.abs(np.asarray(sigma_m, dtype=np.float64)),
                     params.tilt_limit_rad)
    return np.where(gain < 0, -mag, mag)


def action_gains_rad_m(params: DecisionParams) -> np.ndarray:
    """(n_actions,) the signed gain of each action of ``decoder="proportional"`` (rad/m; > 0
    tilts toward +): -g_{G-1} .. -g_0, g_0 .. g_{G-1}."""
    if params.decoder != "proportional":
        raise ValueError(f"decoder={params.decoder!r} has no gains (only 'proportional')")
    gains = np.asarray(params.tilt_gains_rad_m, dtype=np.float64)
    return np.concatenate([-gains[::-1], gains])


def sliding_variable(error_m: np.ndarray, vel_m_s: np.ndarray, params: DecisionParams
                     ) -> np.ndarray:
    """sigma = e + ``sliding_lambda_s`` * v (m) of each (error, velocity) pair."""
    return (np.asarray(error_m, dtype=np.float64)
            + params.sliding_lambda_s * np.asarray(vel_m_s, dtype=np.float64))


def reflex_tilt(pos_m: np.ndarray, vel_m_s: np.ndarray, params: DecisionParams) -> np.ndarray:
    """The protective reflex's tilt of each axis (rad; NaN where it does not act), the shape of
    ``pos_m``: ``-sign(s) * reflex_tilt_rad`` where the stopping point
    s = p + v|v| / (2 ``reflex_decel_m_s2``) of the position ``pos_m`` (m, from the plate
    centre) and velocity ``vel_m_s`` lies beyond ``reflex_edge_m``; all NaN when it is off."""
    p = np.asarray(pos_m, dtype=np.float64)
    if not params.has_reflex:
        return np.full(p.shape, np.nan)
    v = np.asarray(vel_m_s, dtype=np.float64)
    stop = p + v * np.abs(v) / (2.0 * params.reflex_decel_m_s2)
    return np.where(np.abs(stop) > params.reflex_edge_m,
                    -np.sign(stop) * params.reflex_tilt_rad, np.nan)


def potential(error_m: np.ndarray, vel_m_s: np.ndarray, params: DecisionParams) -> np.ndarray:
    """Phi = -|e + potential_lambda_s * v| / potential_scale_m of each (e, v) pair."""
    sigma = (np.asarray(error_m, dtype=np.float64)
             + params.potential_lambda_s * np.asarray(vel_m_s, dtype=np.float64))
    return -np.abs(sigma) / params.potential_scale_m


def potential_reward(phi_prev: np.ndarray, phi: np.ndarray, failed: np.ndarray,
                     params: DecisionParams, gamma: float) -> np.ndarray:
    """The potential-based reward of one step, F = gamma * Phi(s') - Phi(s) (Phi(s') = 0 where
    the ball ``failed``: the episode ended), bounded to +-``potential_clip``, minus
    ``penalty_fail`` where it failed."""
    failed = np.asarray(failed, dtype=bool)
    f = gamma * np.where(failed, 0.0, phi) - phi_prev
    if params.potential_clip > 0:
        f = np.clip(f, -params.potential_clip, params.potential_clip)
    return np.where(failed, f - params.penalty_fail, f)


def correct_action(state: np.ndarray, params: DecisionParams) -> np.ndarray:
    """A reference policy for tests and for measuring learning (no learner uses it).

    ``regions``: outside the target the action that accelerates the ball toward the target;
    in the 10-state target the action that opposes the motion; the 9-state target state has
    no single right action (0). ``sliding``: the action that drives sigma to 0 (action 1,
    toward +, where sigma < 0). ``levels`` decoders, and a proportional decoder of several
    gains (its actions are a direction and a gain), have no such table (``ValueError``).
    """
    s = np.asarray(state)
    if params.decoder == "levels":
        raise ValueError("correct_action has no reference for decoder='levels'")
    if params.n_actions != N_ACTIONS:
        raise ValueError(f"correct_action has no reference for {params.n_actions} actions "
                         f"(one per direction and gain); it needs {N_ACTIONS}")
    if params.encoder == "sliding":
        return (s < len(params.sliding_edges_m) + 1).astype(np.int64)
    reg = state_region(s, params)
    neg_side = (reg == FAR_NEG) | (reg == NEAR_NEG)
    act = np.where(neg_side, 1, 0)
    if params.state_space == 10:
        act = np.where(s == 4, 1, act)
    return act
