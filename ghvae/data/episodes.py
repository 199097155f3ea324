"""Running one collection episode in a `SimEnv`: the simulator side of `ghvae collect`.

An episode is a function of (collection seed, global episode index) only, never of which worker ran it
or how many there were, so a dataset is the same for any --workers, and appending N2 episodes to N1
gives what collecting N1 + N2 at once gives. A scene in which the policy cannot do its part (a goal
episode without a feasible push) is redrawn from the next reset seed.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np

from ghvae.data.policies import ExplorePolicy, GoalPolicy, NoFeasiblePush, make_policy
from ghvae.envs.base import SimEnv
from ghvae.errors import DataError

MOVED_THRESHOLD = 0.01  # metres: an object "moved" in an episode if it got this far from its start
SCENE_DRAWS = 8  # scenes (reset seeds reset_seed, reset_seed + 1, ...) an episode may try for its policy


@dataclass(frozen=True)
class EpisodeSpec:
    index: int  # global episode index in the dataset
    seed: int  # the collection's seed
    policy: str
    steps: int


@dataclass
class EpisodeRecord:
    """steps + 1 frames: the reset frame and one after each action. The last frame's action is zero
    (nothing follows it); windows never use it."""

    index: int
    frames: np.ndarray  # uint8 [T+1, H, W, 3]
    actions: np.ndarray  # float32 [T+1, A]
    ee: np.ndarray  # float32 [T+1, E]
    physics: np.ndarray  # float64 [T+1, S]
    poses: np.ndarray  # float32 [T+1, slots, 7]
    mask: np.ndarray  # float32 [T+1, slots]
    digests: np.ndarray  # int64 [T+1]
    max_displacement: float
    seconds: float  # simulating, rendering and scripting this episode


def episode_generators(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """The reset seed and the policy's generator of one episode."""
    sequence = np.random.SeedSequence([seed, index])
    reset_seed = int(sequence.generate_state(1, dtype=np.uint32)[0])
    return reset_seed, np.random.default_rng(sequence.spawn(1)[0])


def frame_digest(frame: np.ndarray) -> int:
    """A 64-bit digest of a rendered frame, stored per frame so a replay can be checked pixel-exactly
    against what was rendered (the video itself is lossy)."""
    digest = hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


def max_displacement(poses: np.ndarray, mask: np.ndarray) -> float:
    """Largest distance any active object got from where it started ([T, slots, 7], [slots])."""
    if poses.shape[1] == 0:
        return 0.0
    distance = np.linalg.norm(poses[:, :, :3] - poses[:1, :, :3], axis=-1).max(axis=0)
    active = mask > 0.5
    return float(distance[active].max()) if active.any() else 0.0


def start_episode(env: SimEnv, spec: EpisodeSpec) -> ExplorePolicy | GoalPolicy:
    """Reset `env` to the episode's scene (redrawn while the policy finds none it can act in) and return
    its policy, set up at the first recorded frame. Shared by collection and by the planning calibration,
    which replays exploration episodes without rendering them."""
    reset_seed, rng = episode_generators(spec.seed, spec.index)
    for draw in range(SCENE_DRAWS):
        env.reset(seed=reset_seed + draw)
        try:
            policy = make_policy(spec.policy, env, rng, spec.steps)
            break
        except NoFeasiblePush:
            continue
    else:
        raise DataError(
            f"episode {spec.index}: none of {SCENE_DRAWS} scenes of {env.name} (seed {spec.seed}) allowed a "
            f"{spec.policy} episode; this environment's layout does not suit the {spec.policy} policy"
        )
    policy.setup()
    return policy


def run_episode(env: SimEnv, spec: EpisodeSpec) -> EpisodeRecord:
    start = time.perf_counter()
    policy = start_episode(env, spec)
    n = spec.steps + 1
    slots = len(env.object_names)
    record = EpisodeRecord(
        index=spec.index,
        frames=np.empty((n, env.height, env.width, 3), np.uint8),
        actions=np.zeros((n, env.action_dim), np.float32),
        ee=np.empty((n, len(env.ee_state())), np.float32),
        physics=np.empty((n, env.state_size), np.float64),
        poses=np.empty((n, slots, 7), np.float32),
        mask=np.empty((n, slots), np.float32),
        digests=np.empty(n, np.int64),
        max_displacement=0.0,
        seconds=0.0,
    )
    for t in range(n):
        frame = env.render_frame()
        record.frames[t] = frame
        record.digests[t] = frame_digest(frame)
        record.ee[t] = env.ee_state()
        record.physics[t] = env.get_physics_state()
        record.poses[t] = env.object_poses()
        record.mask[t] = env.object_mask()
        if t < spec.steps:
            action = np.clip(policy.act(), env.action_low, env.action_high).astype(np.float32)
            record.actions[t] = action
            env.step(action)
    record.max_displacement = max_displacement(record.poses.astype(np.float64), record.mask[0])
    record.seconds = time.perf_counter() - start
    return record
