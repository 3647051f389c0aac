"""The Wall environment (DINO-WM's DotWall) and its dataset generator; pure numpy, no CLI imports.

Public API:
    step_batch(states, actions, wall_x=32, door_y=30) -> next states     (N, 2) float64
    rollout_batch(states, actions (N, T, 2), wall_x, door_y) -> (N, T + 1, 2)
    render_batch(states, img_size=32, wall_x=32, door_y=30) -> uint8 (N, img_size, img_size, 3)
    sample_start_goal(rng, layout=None) -> (start, goal)                 (2,) float64 each
    sample_layout(rng) -> Layout                                         W in [20, 45), D in [10, 55)
    Layout(wall_x=32, door_y=30); check_states; distance; is_success; SUCCESS_RADIUS = 4.5
    WallEnv, registered with Gymnasium as "mbq/Wall-v0"
    mbq.env.pusht: the PushT world (PushTWorlds, rollout_batch, render_batch, is_success, PushTEnv
        registered as "mbq/PushT-v0"; imported on demand, it needs pymunk)
    Task, get_task(name), task_names(): every world behind one protocol (mbq.env.base); "wall", "pusht"
    mbq.env.data: generate_dataset, save_dataset, load_dataset (imported on demand)
"""

import gymnasium as _gym

from mbq.env.base import BatchSim, Task, get_task, register_task, task_names

from mbq.env.wall import (
    CANVAS,
    DEFAULT_IMG_SIZE,
    DEFAULT_LAYOUT,
    DOT_SIGMA,
    SUCCESS_RADIUS,
    Layout,
    WallEnv,
    check_states,
    distance,
    is_success,
    render_batch,
    rollout_batch,
    sample_layout,
    sample_start_goal,
    step_batch,
    wall_mask,
)

ENV_ID = "mbq/Wall-v0"
PUSHT_ENV_ID = "mbq/PushT-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="mbq.env.wall:WallEnv")
if PUSHT_ENV_ID not in _gym.registry:
    # 300 steps: what the original's gym id declares; planning steps mbq.env.pusht directly, without it
    _gym.register(id=PUSHT_ENV_ID, entry_point="mbq.env.pusht:PushTEnv", max_episode_steps=300)

__all__ = [
    "BatchSim",
    "Task",
    "get_task",
    "register_task",
    "task_names",
    "CANVAS",
    "DEFAULT_IMG_SIZE",
    "DEFAULT_LAYOUT",
    "DOT_SIGMA",
    "ENV_ID",
    "PUSHT_ENV_ID",
    "SUCCESS_RADIUS",
    "Layout",
    "WallEnv",
    "check_states",
    "distance",
    "is_success",
    "render_batch",
    "rollout_batch",
    "sample_layout",
    "sample_start_goal",
    "step_batch",
    "wall_mask",
]
