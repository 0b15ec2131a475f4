"""Environment construction and wrappers: vectorised Brax/MJX envs, tasks defined here, goal
tasks with success predicates, dataset collection and Gymnasium adapters."""
from envs.core import EnvFns, VecEnv, VecEnvState
from envs.registry import available, make, make_fns

__all__ = ["EnvFns", "VecEnv", "VecEnvState", "available", "make", "make_fns"]
