"""Baselines on the same plant as the spiking controller: PPO (stable-baselines3,
:mod:`snnctl.baselines.ppo`) and classical PD / LQR controllers (:mod:`snnctl.baselines.classical`).
Every baseline implements :class:`snnctl.controllers.base.Controller`.

The submodules are imported on demand so that the classical controllers do not pull in
stable-baselines3.
"""
