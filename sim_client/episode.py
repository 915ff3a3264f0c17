"""One episode of a task: seeded reset, a loop of observe -> act -> step, progress.

The same seeded initial conditions are used by every method: episode `i` of task
`t` with seed `s` always samples its layout and the robot's start posture from
`SeedSequence([s, crc32(t), i])`.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from client import schema
from sim_client.env import HOME_NOISE, FrankaEnv
from sim_client.expert import ScriptedExpert
from sim_client.goals import Progress, missed_grasp_phases
from sim_client.tasks import Task, aux_labels, get_task

EXPERT_HOLD_STEPS = 3  # steps recorded after the expert's plan ends
NOISE_CORRELATION = 0.8  # per control step: noise that persists ~5 steps moves the arm visibly


@dataclass(frozen=True)
class Perturbation:
    """How an expert episode departs from a clean one: what collect.json records (under
    these names) and sim_client.labels replays."""

    action_noise: float = 0.0  # DART-style joint noise std (rad/s); the demo records the expert's
    home_noise: float = HOME_NOISE  # the start pose's spread around home (rad per joint)
    miss_rate: float = 0.0  # the share of episodes that begin with a staged missed grasp

    def to_json(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_json(cls, record: dict) -> Perturbation:
        """From a collect.json; keys older collections lack take the defaults."""
        return cls(**{k: float(record.get(k, v)) for k, v in CLEAN.to_json().items()})


CLEAN = Perturbation()


def episode_rng(task: str, seed: int, episode: int) -> np.random.Generator:
    key = zlib.crc32(task.encode())
    return np.random.default_rng(np.random.SeedSequence([seed, key, episode]))


def make_env(task: Task, render: bool = True, home_noise: float = HOME_NOISE) -> FrankaEnv:
    return FrankaEnv(task.scene, prompt=task.prompt, render=render, home_noise=home_noise)


_ENVS: dict[tuple[str, float, bool], FrankaEnv] = {}  # this process's, reused across episodes


def expert_episode(
    task_name: str,
    seed: int,
    episode: int,
    perturbation: Perturbation,
    *,
    render: bool,
    on_step: Callable[[FrankaEnv], None] | None = None,
) -> EpisodeResult:
    """run_expert_episode in this process's env for (task, start spread, rendering), made
    once: what collect's, labels' and trace's workers run per episode. ``on_step(env)``
    after every control step."""
    task = get_task(task_name)
    key = (task_name, perturbation.home_noise, render)
    env = _ENVS.get(key)
    if env is None:
        env = _ENVS[key] = make_env(task, render=render, home_noise=perturbation.home_noise)
    return run_expert_episode(
        env, task, seed, episode,
        on_step=None if on_step is None else lambda _: on_step(env),
        action_noise=perturbation.action_noise, miss_rate=perturbation.miss_rate,
    )  # fmt: skip


def reset_episode(env: FrankaEnv, task: Task, seed: int, episode: int) -> tuple[dict, Progress]:
    rng = episode_rng(task.name, seed, episode)
    obs = env.reset(task.sample_layout(rng), rng)
    progress = Progress(task.goal, env)
    progress.update(env)
    return obs, progress


@dataclass
class EpisodeResult:
    task: str
    seed: int
    episode: int
    success: bool
    waypoints: dict[str, bool]
    steps: int
    observations: list[dict] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    aux: list[np.ndarray] = field(default_factory=list)  # tasks.aux_labels per recorded step
    info: dict = field(default_factory=dict)

    def demo(self) -> dict[str, np.ndarray]:
        """The episode in the server's demo upload format (see docs/DESIGN.md)."""
        out = {
            key: np.stack([o[key] for o in self.observations]).astype(np.uint8)
            for key in schema.IMAGE_KEYS
        }
        out[schema.STATE] = np.stack([o[schema.STATE] for o in self.observations]).astype(
            np.float32
        )
        out[schema.ACTIONS] = np.stack(self.actions).astype(np.float32)
        out[schema.PROMPT] = np.array(self.observations[0][schema.PROMPT])
        return out


class JointNoise:
    """DART-style perturbation: temporally correlated Gaussian noise on the joint velocities.

    The arm executes expert action + noise while the demo records the expert's own
    action, so the demos show the expert recovering from states a perfect run never
    visits (Laskey et al., 2017). Stationary std ``sigma`` rad/s per joint.
    """

    def __init__(self, sigma: float, rng: np.random.Generator) -> None:
        self.sigma = sigma
        self.rng = rng
        self.value = np.zeros(7)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        if self.sigma <= 0:
            return action
        fresh = self.rng.normal(0.0, self.sigma, 7)
        rho = NOISE_CORRELATION
        self.value = rho * self.value + np.sqrt(1 - rho**2) * fresh
        out = action.copy()
        out[:7] += self.value
        return out


def staged_miss(
    env: FrankaEnv, task: Task, seed: int, episode: int, rate: float
) -> ScriptedExpert | None:
    """The episode's staged missed grasp, if its draw falls under `rate` and its plan
    grasps an object at its centre first."""
    obj = task.goal.miss_target()
    key = zlib.crc32(task.name.encode())
    rng = np.random.default_rng(np.random.SeedSequence([seed, key, episode, 2]))
    if obj is None or rng.uniform() >= rate:
        return None
    return ScriptedExpert(env, missed_grasp_phases(obj, rng))


def noise_rng(task: str, seed: int, episode: int) -> np.random.Generator:
    """Noise draws independent of the layout's (episode_rng stays what it always was)."""
    return np.random.default_rng(
        np.random.SeedSequence([seed, zlib.crc32(task.encode()), episode, 1])
    )


def run_expert_episode(
    env: FrankaEnv,
    task: Task,
    seed: int,
    episode: int,
    record: bool = True,
    on_step: Callable[[dict], None] | None = None,
    action_noise: float = 0.0,
    miss_rate: float = 0.0,
) -> EpisodeResult:
    """Let the scripted expert do the task; obs[t] pairs with the action taken after it.

    ``action_noise`` > 0 perturbs the executed joint velocities (JointNoise); the
    recorded actions stay the expert's.
    ``miss_rate``: the share of episodes (drawn per episode, seeded) that begin with a
    staged missed grasp (goals.missed_grasp_phases): the arm goes down beside the object
    and closes on nothing, while the demo records the expert's own actions from those
    states, so the demos show how to recover from a miss (open, go back above, grasp).
    """
    obs, progress = reset_episode(env, task, seed, episode)
    expert = ScriptedExpert(env, task.goal.plan())
    noise = JointNoise(action_noise, noise_rng(task.name, seed, episode))
    miss = staged_miss(env, task, seed, episode, miss_rate)
    observations, actions, aux = [], [], []
    hold = 0
    while env.steps < task.max_steps and hold < EXPERT_HOLD_STEPS:
        executed = miss.act() if miss is not None else None
        if miss is not None and not miss.done:
            # The demo records what the expert would do from here (open, back above the
            # object), while the arm carries out the staged miss.
            action = ScriptedExpert(env, task.goal.plan()).act().astype(np.float32)
        else:
            miss = None  # the expert takes over from wherever the miss left the arm
            action = executed = expert.act().astype(np.float32)
        if record:
            observations.append(obs)
            actions.append(action)
            aux.append(aux_labels(task, env))
        if on_step is not None:
            on_step(obs)
        obs = env.step(noise.perturb(executed.astype(np.float32)))
        progress.update(env)
        hold += int(expert.done)
    return EpisodeResult(
        task=task.name,
        seed=seed,
        episode=episode,
        success=progress.success,
        waypoints=dict(progress.reached),
        steps=env.steps,
        observations=observations,
        actions=actions,
        aux=aux,
        info={"timeouts": expert.timeouts, "first_step": progress.first_step},
    )
