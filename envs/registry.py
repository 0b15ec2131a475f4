"""`envs.make`: one entry point for every environment, by name."""
from __future__ import annotations

from envs.brax_env import BACKENDS, BRAX_ENVS, brax_env_fns
from envs.core import EnvFns, VecEnv

LOCAL_ENVS = ("point_mass", "notifications")
# environments whose episodes end early only on failure (falling over, the pole dropping); every
# other one here ends only at its time limit. A learned reward whose constant preferences cannot
# fix should then make staying in the episode pay (experiments.preferences.default_reward_shift)
ENDS_ON_FAILURE = frozenset({"inverted_pendulum", "inverted_double_pendulum", "hopper", "walker2d", "ant",
                             "humanoid"})


def available() -> tuple[str, ...]:
    """Names `make` accepts."""
    return BRAX_ENVS + LOCAL_ENVS


def ends_on_failure(name: str) -> bool:
    """Whether `name`'s episodes terminate early, and then only on failure (else: time limit only)."""
    if name not in available():
        raise ValueError(f"unknown environment {name!r}; available: {', '.join(available())}")
    return name in ENDS_ON_FAILURE


def make_fns(name: str, backend: str = "mjx") -> EnvFns:
    """Single-environment functions for `name`."""
    if name == "point_mass":
        from envs.point_mass import point_mass_fns
        return point_mass_fns()
    if name == "notifications":
        from envs.notifications import notification_fns
        return notification_fns()
    if name in BRAX_ENVS:
        return brax_env_fns(name, backend=backend)
    raise ValueError(f"unknown environment {name!r}; available: {', '.join(available())}")


def make(name: str, num_envs: int = 1, backend: str = "mjx", max_episode_steps: int | None = None,
         autoreset: str = "cached", normalize_obs: bool = False) -> VecEnv:
    """A vectorised, auto-resetting environment with pure `reset(key)` / `step(state, action)`.

    backend: "mjx" (default) or a faster Brax pipeline ("generalized", "positional", "spring") for
    Brax tasks; tasks defined in this repository always run on MJX.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    return VecEnv(make_fns(name, backend), num_envs, max_episode_steps=max_episode_steps,
                  autoreset=autoreset, normalize_obs=normalize_obs)
