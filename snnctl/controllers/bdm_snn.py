"""The BDM-SNN controller: one spiking basal-ganglia network per axis and plate (per
network of a :class:`~snnctl.tasks.Task`), learning online by R-STDP from the task's reward.

Encoding and decoding are the task's (:class:`~snnctl.tasks.plate.PlateTask` by default:
each axis' error and velocity become a state of :mod:`snnctl.physics.decision`, an action a tilt
as a fraction of ``max_tilt_rad``). All N*B networks (row = N*plate + network; x then y on
the plate) run in one batched network call; network row k has seed ``seed + k``.

Learning: the reward of each step (the env's per-axis reward, or the task's potential-based
reward once the next observation is seen) is summed over a decision's hold with the critic's
discount per step and delivered before the next decision, with the factor gamma^k of the
next state's value (semi-MDP credit; k = 1 without holds). A step whose ``info["t_s"]`` is 0
is the first observation of a new episode (a vector env's autoreset), not the outcome of an
action, and a step observed through a serial-line gap (``info["predicted"]``) is a
prediction: neither teaches anything. A terminated episode's reward is delivered at once
with V(s') = 0 and its networks' eligibility and dopamine are cleared.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from copy import deepcopy
from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
import torch

from snnctl.controllers.base import Controller, ControllerKind
from snnctl.physics import decision as dp
from snnctl.physics.params import PlantParams
from snnctl.snn.bdm import BDMSNN
from snnctl.snn.config import BDMSNNConfig
from snnctl.snn.nograd import no_grad
from snnctl.snn.rstdp import make_rule
from snnctl.snn.structure import Decision
from snnctl.spec import RunSpec
from snnctl.tasks import Task, make_task

SYNOPS_SAMPLE_EVERY = 20
"""Every this-many-th decision of the networks records its spikes to count its synaptic
operations (spikes times fan-out; the others are not recorded: recording costs time). The
sample is regular in the decision count, so its mean estimates every decision's."""
WARM_UP_DECISIONS = 2
"""Decisions of the warm-up copy: the second delivers the first's reward (every kernel of a
decision and of learning then ran once)."""
RUN_ONLY_FIELDS = ("backend", "learn")
"""Config fields that say how the networks run, not what they are: a checkpoint loads into a
controller whose value differs (``learn=false`` evaluates frozen weights)."""


def _differing(current: dict[str, Any], saved: dict[str, Any], cls: type) -> list[str]:
    """Fields where ``saved`` (read as this version reads ``cls``: deprecated fields mapped,
    absent fields their defaults) differs from ``current``; unknown saved fields too."""
    unknown = sorted(set(saved) - set(current))
    if unknown:
        return unknown
    normal = dataclasses.asdict(cls(**saved))
    return sorted(k for k in current if _plain(current[k]) != _plain(normal[k]))


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, (tuple, list)) else v


def checkpoint_config(state: Mapping[str, Any], config: BDMSNNConfig
                      ) -> tuple[BDMSNNConfig, list[str]]:
    """The config a controller must have to load ``state`` (a :meth:`BDMSNNController.
    state_dict`): the saved one with this run's fields of :data:`RUN_ONLY_FIELDS`; and the
    other fields in which ``config`` differs from it."""
    saved = dict(state["config"])
    current = dataclasses.asdict(config)
    differ = [k for k in _differing(current, saved, BDMSNNConfig) if k not in RUN_ONLY_FIELDS]
    known = {k: v for k, v in saved.items() if k in current}
    merged = BDMSNNConfig(**{**known, **{k: current[k] for k in RUN_ONLY_FIELDS}})
    return merged, differ


class BDMSNNController:
    """The spiking controller behind the :class:`~snnctl.controllers.base.Controller` protocol.

    Args:
        plant, decision: the plate and its decision problem (a :class:`PlateTask` is built
            from them unless ``task`` is given).
        config: the network and rule constants.
        seed: seed of network row 0 (row k: ``seed + k``).
        task: another plant's task (then ``plant`` / ``decision`` only describe the run).
    """

    name = "bdm_snn"

    def __init__(self, plant: PlantParams, decision: Any, config: BDMSNNConfig,
                 seed: int = 0, task: Task | None = None):
        if not isinstance(config, BDMSNNConfig):
            raise ValueError(f"config must be a BDMSNNConfig; got {type(config).__name__}")
        self.plant = plant
        if isinstance(decision, dp.DecisionParams) and decision.encoder == "regions" \
                and decision.state_space != config.state_space:
            decision = decision.replace(state_space=config.state_space)
        self.decision = decision
        """The task's config (the plate's DecisionParams, or another plant's task config)."""
        self.task: Task = task if task is not None else make_task(plant, decision)
        self.config = config
        self.seed = int(seed)
        self.n_plates = 1
        self.n_networks = int(self.task.n_networks)
        self.network = BDMSNN(config, self.task.n_states, self.task.n_actions,
                              batch=self.n_networks, seeds=self._seeds(1))
        self.network.explore = config.learn
        self.rule = make_rule(self.network, config)
        self.record_raster = False
        """Keep every neuron's spikes of each decision (for :meth:`last_raster`; the run's
        TensorBoard logger turns it on for the decision period before each raster it logs)."""
        self._last: Decision | None = None
        self._raster: Decision | None = None
        self._fan_out = self.network.fan_out()
        self._synops = np.zeros(3)
        """Decisions made; of them sampled; synaptic operations of the sampled decisions,
        summed over the plates' networks and divided by the plates (a run's statistics: an
        episode's reset keeps them)."""
        self._new_episodes(None)

    @property
    def backend(self) -> str:
        """The name of the backend the networks run on (``controller.backend``, resolved)."""
        return self.network.backend.name

    def _seeds(self, plates: int) -> np.ndarray:
        return self.seed + np.arange(plates * self.n_networks, dtype=np.int64)

    def _new_episodes(self, rows: np.ndarray | None) -> None:
        """Forget the hold and the rewards in progress of ``rows`` (B*N,) bool (None: all)."""
        n = self.n_plates * self.n_networks
        if rows is None:
            self.task.reset(self.n_plates)
            self._hold = np.zeros((self.n_plates, self.n_networks, 2), dtype=np.int64)
            """(B, N, 2) the held action and the state it was decided in."""
            self._holding = np.zeros(self.n_plates, dtype=bool)
            """(B,) the plate has a held action (a plate reset mid-hold has none: level)."""
            self._acc = np.zeros(n)
            """(B*N,) the current hold's rewards summed with gamma^i."""
            self._credit = np.zeros(n, dtype=bool)
            """(B*N,) the current hold's decision may be credited."""
            self._wait = np.zeros(n, dtype=bool)
            """(B*N,) a shaped reward waiting for the next potential: only in the state of a
            checkpoint written by an snnctl that completed it at the next decision (this one
            completes it in :meth:`observe`); :meth:`predict` completes it then."""
            self._phi = np.zeros(n)
            """(B*N,) the potential of the last encoded state."""
            self._next: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
            """(observation, states, potentials) of :meth:`observe`'s next observation, for
            :meth:`predict` on the same observation (None: none kept)."""
            self._i = 0
            """Steps of the current hold so far (holds are in step across the batch)."""
            self._decided = False
            self._seen = np.zeros((self.n_plates, self.n_networks), dtype=np.int64)
            """(B, N) the state each network's action of the last step was decided in."""
            self._decided_now = np.zeros(self.n_plates, dtype=bool)
            """(B,) the last step began with a decision."""
            self._step_reward = np.full((self.n_plates, self.n_networks), np.nan)
            """(B, N) the reward of the last step as the rule receives it (undiscounted; NaN
            where the step is not credited)."""
            self._override = np.zeros((self.n_plates, self.n_networks), dtype=bool)
            """(B, N) the task's reflex overrode the network's action on the last step (its
            decision is then not credited)."""
            return
        self.task.reset(self.n_plates, rows.reshape(-1, self.n_networks)[:, 0])
        self._acc[rows] = 0.0
        self._credit[rows] = False
        self._wait[rows] = False
        self._next = None
        self._hold.reshape(-1, 2)[rows] = 0
        self._holding &= ~rows.reshape(-1, self.n_networks)[:, 0]

    # --- protocol -----------------------------------------------------------------------------
    def reset(self, batch: int = 1, seed: int | None = None) -> None:
        """New episodes for ``batch`` plates. The weights (and everything learned) are kept
        when the batch is unchanged; another ``seed`` then only re-seeds the networks'
        exploration and tie-break streams (a loaded controller evaluated on another seed).
        Another batch makes fresh networks."""
        if not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ValueError(f"batch={batch!r} must be an integer >= 1")
        new_seed = self.seed if seed is None else int(seed)
        if batch != self.n_plates:
            self.seed, self.n_plates = new_seed, int(batch)
            self.network.resize(batch * self.n_networks, self._seeds(batch))
            self.rule.resize(batch * self.n_networks)
        elif new_seed != self.seed:
            self.seed = new_seed
            self.network.reseed(self._seeds(batch))
        self.network.reset_state()
        self.rule.reset_state()
        self._last = self._raster = None
        self._new_episodes(None)

    def set_learning(self, flag: bool) -> None:
        """Switch online learning (and its exploration noise) on or off; weights are kept."""
        self.config = self.config.replace(learn=bool(flag))
        self.network.explore = bool(flag)

    def states(self, obs: np.ndarray) -> np.ndarray:
        """(B, N) discrete state of each network for observations (B, ...)."""
        return self.task.encode(obs)[0]

    @property
    def decision_period_steps(self) -> int:
        """Env steps between two decisions (the task's hold)."""
        return int(self.task.hold_steps)

    @no_grad
    def predict(self, obs: np.ndarray) -> np.ndarray:
        """The env's actions for observations (B, ...) (plate: (B, 2) in [-1, 1])."""
        shape = np.shape(obs)
        n_obs = shape[0] if len(shape) > 1 else 1
        if n_obs != self.n_plates:
            raise ValueError(f"got {n_obs} observations for {self.n_plates} plates; "
                             f"call reset(batch={n_obs}) first")
        states, phi = self._encode(obs)
        if phi is not None:
            if np.count_nonzero(self._wait):      # (a checkpoint's; cheaper than .any())
                self._complete_shaped(self._wait, phi)
                self._wait[:] = False
            self._phi = phi
        decide = not self._decided or self._i >= self.task.hold_steps
        if decide:
            self._decide(states)
        self._decided_now[:] = decide
        self._seen = self._hold[..., 1].copy()
        cmd = self.task.act(self._hold[..., 0], self._hold[..., 1], self._holding)
        over = self.task.overrides
        if over is not None:                 # a reflex sent its tilt: the action was not taken
            self._override = np.array(over, dtype=bool)
            self._credit &= ~self._override.reshape(-1)
        return cmd

    def _encode(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(B, N) states and (B*N,) potentials (None: not a shaped task) of ``obs``: those
        :meth:`observe` computed when ``obs`` is its next observation (the task's state has
        not changed since), else encoded now."""
        kept, self._next = self._next, None
        if kept is not None and np.array_equal(np.asarray(obs), kept[0]):
            return kept[1], kept[2]
        states, phi = self.task.encode(obs)
        return states, (None if phi is None else phi.reshape(-1))

    def _complete_shaped(self, rows: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Add the potential-based reward of the last step to the hold's sum in ``rows``
        (B*N,) given the potentials ``phi`` (B*N,) of the state it led to; returns it."""
        f = self.task.shaped_reward(self._phi.reshape(-1, self.n_networks),
                                    phi.reshape(-1, self.n_networks),
                                    self.config.td_discount).reshape(-1)
        self._acc += np.where(rows, self._weight(self._i - 1) * f, 0.0)
        return f

    def _weight(self, i: int) -> float:
        """gamma^i: the weight of the hold's i-th step reward."""
        return self.config.td_discount ** i

    def _decide(self, states: np.ndarray) -> None:
        """Deliver the finished hold's reward (before the decision: its TD error needs the
        new state), then decide for every network."""
        if self._decided and self.config.learn and np.count_nonzero(self._credit):
            self.rule.reward(self._acc, self._credit, discount=self._weight(self._i))
        sample = self._synops[0] % SYNOPS_SAMPLE_EVERY == 0
        self._synops[0] += 1
        out = self.network(torch.from_numpy(states.reshape(-1)),
                           record=self.record_raster or bool(sample))
        self._last = out
        if sample and out.raster is not None:
            self._count_synops(out)
        if self.record_raster and out.raster is not None:   # (a synops sample is not kept)
            self._raster = out
        self._hold[..., 0] = out.action.numpy().reshape(-1, self.n_networks)
        self._hold[..., 1] = states
        self._acc[:] = 0.0
        self._credit[:] = True
        self._holding[:] = True
        self._i = 0
        self._decided = True

    @no_grad
    def observe(self, obs_next: np.ndarray, axis_reward: np.ndarray, info: Mapping[str, Any],
                terminated: np.ndarray) -> None:
        """The env's answer to the last :meth:`predict`: the next observations (B, ...),
        per-network rewards (B, N) (the plate's ``info["axis_reward"]``), ``info`` and the
        (B,) terminated flags. A potential-based reward is completed from the next
        observation's potential here, so that the step's reward is known when it ends."""
        N = self.n_networks
        term = np.asarray(terminated, dtype=bool).reshape(-1)
        if term.shape[0] != self.n_plates:
            raise ValueError(f"terminated has {term.shape[0]} plates; expected {self.n_plates}")
        r = self.task.reward(axis_reward, info, term, self._phi.reshape(-1, N),
                             self.config.td_discount)
        if r.shape != (self.n_plates, N):
            raise ValueError(f"the reward has shape {r.shape}; expected ({self.n_plates}, {N})")
        if np.count_nonzero(np.isfinite(r)) != r.size:
            raise ValueError("the reward must be finite")
        term_rows = np.repeat(term, N)
        t_s = None if info is None else info.get("t_s")
        predicted = None if info is None else info.get("predicted")
        if t_s is not None:       # an autoreset step: its action was not applied
            self._credit &= np.repeat(np.asarray(t_s, dtype=np.float64).reshape(-1) > 0, N)
        if predicted is not None:   # an observation predicted through a serial-line gap
            self._credit &= np.repeat(~np.asarray(predicted, dtype=bool).reshape(-1), N)
        w = self._weight(self._i)
        step_reward = r.reshape(-1).copy()
        if self.task.shaped:
            self._acc += np.where(term_rows, w * step_reward, 0.0)
            waiting = self._credit & ~term_rows
        else:
            self._acc += w * step_reward
        self._i += 1
        step_reward[~self._credit] = np.nan
        if np.count_nonzero(term):
            if self.config.learn:
                self.rule.reward(self._acc, self._credit & term_rows, terminal=term_rows)
            self.rule.reset_state(torch.from_numpy(term_rows))
            self._new_episodes(term_rows)
        if self.task.shaped and np.count_nonzero(waiting):
            states, potential = self.task.encode(obs_next)
            if potential is None:
                raise ValueError(f"the shaped task {self.task.name!r} gave no potential")
            phi = potential.reshape(-1)
            f = self._complete_shaped(waiting, phi)
            step_reward = np.where(waiting, f, step_reward)
            self._next = (np.array(obs_next, copy=True), states, phi)
        self._step_reward = step_reward.reshape(-1, N)

    def last_step(self) -> dict[str, np.ndarray]:
        """What the networks saw and did on the last step (:class:`BDMSNNKind`): ``state``
        (B, N), ``decided`` (B,), ``reward`` (B, N); with a task's reflex, ``reflex`` (B, N)
        bool, the reflex's tilt was sent instead of the network's."""
        out = {"state": self._seen, "decided": self._decided_now, "reward": self._step_reward}
        if self.task.overrides is not None:
            out["reflex"] = self._override
        return out

    # --- state --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Weights, visits, noise-stream positions, rule state, config and batch."""
        return {
            "config": dataclasses.asdict(self.config),
            "decision": dataclasses.asdict(self.decision),
            "seed": self.seed,
            "n_plates": self.n_plates,
            "network": {k: v.clone() for k, v in self.network.state_dict().items()},
            "rule": {k: v.clone() for k, v in self.rule.state_dict().items()},
            "task": {k: torch.from_numpy(np.array(v)) for k, v in self.task.state_dict().items()},
            "hold": {"action_state": torch.from_numpy(self._hold.copy()),
                     "holding": torch.from_numpy(self._holding.copy()),
                     "reward_sum": torch.from_numpy(self._acc.copy()),
                     "credit": torch.from_numpy(self._credit.copy()),
                     "waiting": torch.from_numpy(self._wait.copy()),
                     "potential": torch.from_numpy(self._phi.copy()),
                     "steps": self._i, "decided": self._decided},
            "synops": torch.from_numpy(self._synops.copy()),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`. Every config field the state recorded must equal this
        controller's; a field added since (absent from the state) must hold its default."""
        _, differ = checkpoint_config(state, self.config)
        if differ:
            raise ValueError(f"state_dict config differs from this controller's config in "
                             f"{differ}; build the controller with the run's own config "
                             f"(snnctl.runs.session.load_trained) instead")
        task_differ = _differing(dataclasses.asdict(self.decision), dict(state["decision"]),
                                 type(self.decision))
        if task_differ:
            saved = dict(state["decision"])
            shown = ", ".join(f"task.{k}={saved.get(k)!r} (this run: "
                              f"{getattr(self.decision, k)!r})" for k in task_differ[:4])
            raise ValueError(f"the state was made for another task: its decision problem "
                             f"has {shown}{' ...' if len(task_differ) > 4 else ''}; run it "
                             f"with the task it was trained on")
        plates = int(state["n_plates"])
        self.seed = int(state["seed"])
        self.n_plates = plates
        self.network.resize(plates * self.n_networks, self._seeds(plates))
        self.rule.resize(plates * self.n_networks)
        self.network.load_state_dict(state["network"])
        self.rule.load_state_dict(state["rule"])
        self._last = self._raster = None
        self._new_episodes(None)
        synops = state.get("synops")       # (checkpoints from before it was counted: none)
        self._synops = np.zeros(3) if synops is None else \
            torch.as_tensor(synops, dtype=torch.float64).numpy().copy()
        if self._synops.shape != (3,):
            raise ValueError(f"synops has shape {self._synops.shape}; expected (3,)")
        if "task" in state:            # (checkpoints from before tasks and holds have none)
            self.task.load_state_dict({k: torch.as_tensor(v).numpy()
                                       for k, v in state["task"].items()})
        hold = state.get("hold")
        if hold is not None:
            arr = {k: torch.as_tensor(v).numpy().copy() for k, v in hold.items()
                   if k not in ("steps", "decided")}
            self._hold = arr["action_state"].astype(np.int64)
            self._holding = arr["holding"].astype(bool)
            self._acc = arr["reward_sum"].astype(np.float64)
            self._credit = arr["credit"].astype(bool)
            self._wait = arr["waiting"].astype(bool)
            self._phi = arr["potential"].astype(np.float64)
            self._i, self._decided = int(hold["steps"]), bool(hold["decided"])
        else:                          # the paper's flow: each step's reward was delivered
            self._decided = bool(self.rule.has_decision.any())
            self._i = 1

    # --- diagnostics --------------------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        """Plastic weights (magnitudes) by target: {"StrD1", "StrD2"} -> (B, N, ns, na)."""
        out = {}
        for name, w in self.network.weights().items():
            target = self.network.specs[name].target
            out[target] = w.detach().cpu().numpy().reshape(self.n_plates, self.n_networks,
                                                           self.network.ns, self.network.na)
        return out

    def _count_synops(self, out: Decision) -> None:
        """Add a recorded decision's synaptic operations: each network's spikes over its
        decision's steps, times each neuron's fan-out."""
        raster = out.raster
        if raster is None:
            return
        steps = out.steps.to(torch.int64)
        live = torch.arange(raster.shape[0])[:, None] < steps[None, :]      # (T, B)
        spikes = (raster & live[..., None]).sum(dim=0).to(torch.float64)    # (B, N)
        self._synops[1] += 1
        self._synops[2] += float((spikes @ self._fan_out).sum()) / self.n_plates

    def synops_per_decision(self) -> float | None:
        """Mean synaptic operations of one decision of one plate (all its axes' networks:
        spikes times fan-out) over the sampled decisions so far (None: none yet)."""
        return float(self._synops[2] / self._synops[1]) if self._synops[1] else None

    def last_raster(self) -> dict[str, np.ndarray]:
        """Per population, (T, n) bool spikes of the last recorded decision (``record_raster``)
        of plate 0, axis x; empty when none was recorded."""
        out = self._raster
        if out is None or out.raster is None:
            return {}
        T = int(out.steps[0])
        r = out.raster[:T, 0].cpu().numpy()
        return {name: r[:, sl] for name, sl in self.network.slices.items()}

    def pm_rates(self) -> np.ndarray:
        """(B*N, na) PM spikes per network step of each network's last decision."""
        if self._last is None:
            raise RuntimeError("the controller has made no decision yet")
        out = self._last
        steps = out.steps.clamp_min(1).to(torch.float64)[:, None]
        return (out.pm_spikes.to(torch.float64) / steps).cpu().numpy()

    def last_decision_steps(self) -> np.ndarray:
        """(B, 2) network steps each axis' last decision took (empty before any decision)."""
        if self._last is None:
            return np.zeros((0, self.n_networks), dtype=np.int64)
        return self._last.steps.cpu().numpy().reshape(-1, self.n_networks)

    def silent_decisions(self) -> np.ndarray:
        """(B, 2) bool: the last decision's network was silent (random fallback action)."""
        if self._last is None:
            return np.zeros((0, self.n_networks), dtype=bool)
        return self._last.silent.cpu().numpy().reshape(-1, self.n_networks)


class BDMSNNKind(ControllerKind):
    """``controller=bdm_snn``: the spiking controller, learning online (``controller.learn``).

    It records, per step, the state each network's action was decided in (``state``;
    predicted over the command delay under ``task.predict_delay``), whether the step began
    with a decision (``decided``; a decision holds ``task.hold_steps`` steps), and the reward
    its rule received for the step (``reward``: undiscounted; under ``task.reward=potential``
    the potential-based reward; NaN on a step that is not credited, an autoreset's or a
    serial-line gap's); under a task's reflex (``task.reflex_edge_m`` > 0) whether the reflex
    overrode the network's action (``reflex``). Loaded from a checkpoint, it takes the
    checkpoint's network and rule config (all but :data:`RUN_ONLY_FIELDS`).
    """

    name: ClassVar[str] = "bdm_snn"
    config_type: ClassVar[type | None] = BDMSNNConfig
    learns: ClassVar[bool] = True

    def build(self, spec: RunSpec, run_dir: Path | None) -> Controller:
        return BDMSNNController(spec.plant, spec.task, spec.controller_config, seed=spec.seed)

    def with_checkpoint_config(self, spec: RunSpec, state: Mapping[str, Any]
                               ) -> tuple[RunSpec, list[str]]:
        config, differ = checkpoint_config(state, spec.controller_config)
        return dataclasses.replace(spec, controller_config=config), differ

    def warm_up(self, controller: Controller, obs: np.ndarray, env_reward: np.ndarray) -> None:
        copy = deepcopy(cast(BDMSNNController, controller))
        copy.record_raster = False
        batch = np.asarray(obs)[None]
        for _ in range(WARM_UP_DECISIONS * copy.decision_period_steps):
            copy.predict(batch)
            copy.observe(batch, env_reward, {"t_s": np.full(1, 1.0)}, np.zeros(1, bool))
        cast(BDMSNNController, controller).network.prepare()   # (the copy's caches are its own)

    def learning_config(self, config: Any, flag: bool) -> Any:
        return config.replace(learn=bool(flag))

    def is_learning(self, controller: Controller) -> bool:
        return bool(cast(BDMSNNController, controller).config.learn)

    def set_learning(self, controller: Controller, flag: bool) -> None:
        cast(BDMSNNController, controller).set_learning(flag)

    def record(self, controller: Controller) -> dict[str, np.ndarray]:
        return cast(BDMSNNController, controller).last_step()

    def meta(self, controller: Controller) -> dict[str, Any]:
        ctrl = cast(BDMSNNController, controller)
        return {"backend": ctrl.backend, "synops_per_decision": ctrl.synops_per_decision()}


KIND = BDMSNNKind()
"""The registered kind (:data:`snnctl.controllers.base.CONTROLLERS`)."""
