"""Tasks: what a spiking controller's networks see, do and are rewarded for on one plant
(:mod:`snnctl.tasks.base`), for the plate (:mod:`.plate`) and CartPole (:mod:`.cartpole`)."""

from snnctl.physics.decision import DecisionParams
from snnctl.tasks.base import TASKS, Task, make_task, observation_batch, register_task, task_kind
from snnctl.tasks.cartpole import CartPoleParams, CartPoleTask
from snnctl.tasks.plate import PlateTask

register_task("plate", DecisionParams, PlateTask)
register_task("cartpole", CartPoleParams, lambda plant, params: CartPoleTask(params))

__all__ = ["TASKS", "Task", "make_task", "observation_batch", "register_task", "task_kind",
           "PlateTask", "CartPoleTask", "CartPoleParams"]
