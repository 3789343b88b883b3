"""The batched planner: many plans in one flat loop of solver steps.

:mod:`.engine` runs the loop (a work queue of problems on a fixed number of lanes),
:mod:`.searches` the guide-path searches of the lanes that change rounds, and
:mod:`.shared_maps` the maps that the batch's problems share.
"""

from jaxfly.planner.batch.engine import BatchConfig, Steps, plan_batch, plan_batch_with_steps
from jaxfly.planner.batch.shared_maps import take

__all__ = ["BatchConfig", "Steps", "plan_batch", "plan_batch_with_steps", "take"]
