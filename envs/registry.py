"""`envs.make`: one entry point for every environment, by name."""
from __future__ import annotations

from envs.brax_env import BACKENDS as BRAX_BACKENDS
from envs.brax_env import BRAX_ENVS, brax_env_fns
from envs.core import EnvFns, VecEnv

LOCAL_ENVS = ("point_mass", "notifications")
# "jax": the closed-form point mass (envs.point_mass.point_mass_jax_fns); no other task has one
BACKENDS = BRAX_BACKENDS + ("jax",)
# environments whose episodes end early only on failure (falling over, the pole dropping); every
# other one here ends only at its time limit. A learned reward whose constant preferences cannot
# fix should then make staying in the episode pay (`failure_reward_shift`)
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


def failure_reward_shift(name: str, shift: float) -> float:
    """`shift` where `name`'s episodes end only on failure, 0 elsewhere: the constant a learned,
    standardised reward gets per step so that staying in the episode pays. The online preference
    loop passes +1, the offline one +3 (experiments.preferences / experiments.offline_preferences)."""
    return float(shift) if ends_on_failure(name) else 0.0


def make_fns(name: str, backend: str = "mjx") -> EnvFns:
    """Single-environment functions for `name`."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if name == "point_mass":
        from envs.point_mass import point_mass_fns, point_mass_jax_fns
        return point_mass_jax_fns() if backend == "jax" else point_mass_fns()
    if name == "notifications":
        from envs.notifications import notification_fns
        return notification_fns()
    if name in BRAX_ENVS:
        if backend == "jax":
            raise ValueError(f"backend 'jax' exists only for point_mass, not for {name!r}; "
                             f"choose one of {BRAX_BACKENDS}")
        return brax_env_fns(name, backend=backend)
    raise ValueError(f"unknown environment {name!r}; available: {', '.join(available())}")


def make(name: str, num_envs: int = 1, backend: str = "mjx", max_episode_steps: int | None = None,
         autoreset: str = "cached", normalize_obs: bool = False) -> VecEnv:
    """A vectorised, auto-resetting environment with pure `reset(key)` / `step(state, action)`.

    backend: "mjx" (default), "mjx-fast" (MJX with fewer solver iterations: envs.brax_env) or a faster
    Brax pipeline ("generalized", "positional", "spring") for Brax tasks. point_mass runs on MJX under every one of those, and in closed form under "jax"
    (quick to compile; see envs.point_mass); notifications is pure JAX whatever the backend.
    """
    return VecEnv(make_fns(name, backend), num_envs, max_episode_steps=max_episode_steps,
                  autoreset=autoreset, normalize_obs=normalize_obs)
