"""A simulated notification system in JAX, for offline RL on logged data (discrete actions).

Each environment copy is one user over `EPISODE_DAYS` days; every step is one day and the policy
chooses to send nothing (action 0) or one notification of content type k (action k, 1..K).
Latent, unobserved user state:
- engagement e ∈ [0, 1]: drives clicks and organic visits, rises with clicks and decays slowly;
- fatigue f ≥ 0: rises with every notification, decays geometrically; above a threshold it erodes
  engagement, so over-sending lowers future clicks and visits;
- content preferences p_k ∈ [0, 1], drawn per user at reset.
A sent notification of type k is clicked with probability σ(c0 + c1 e + c2 p_k - c3 f). Reward = click.
The user visits the product that day ("active") with probability σ(v0 + v1 e + 0.5 click).
Observation (what the platform logs): EMAs of sends, clicks and active days, per-type click-through
EMAs, days since last visit (scaled), and the day of the episode (scaled): 4 + K numbers.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import EnvFns
from rl_core.types import EnvSpec

NUM_TYPES = 3
EPISODE_DAYS = 60
EMA = 0.8
C0, C1, C2, C3 = -2.5, 3.0, 2.0, 0.8  # click logit coefficients
V0, V1 = -2.0, 4.0  # organic visit logit coefficients
FATIGUE_DECAY, FATIGUE_THRESHOLD = 0.7, 1.5
ENGAGE_GAIN, ENGAGE_LOSS, ENGAGE_DECAY = 0.08, 0.06, 0.01


@struct.dataclass
class UserState:
    engagement: jax.Array
    fatigue: jax.Array
    prefs: jax.Array  # [K]
    ema_send: jax.Array
    ema_click: jax.Array
    ema_active: jax.Array
    ema_ctr: jax.Array  # [K] per-type click-through estimate the platform keeps
    since_visit: jax.Array
    day: jax.Array
    key: jax.Array


def observe(u: UserState) -> jax.Array:
    return jnp.concatenate([jnp.stack([u.ema_send, u.ema_click, u.ema_active, jnp.minimum(u.since_visit, 14.0) / 14.0]),
                            u.ema_ctr, jnp.array([u.day / EPISODE_DAYS])]).astype(jnp.float32)


def click_probability(u: UserState, content: jax.Array) -> jax.Array:
    """P(click | send content type `content` ∈ 0..K-1) for user state u."""
    return jax.nn.sigmoid(C0 + C1 * u.engagement + C2 * u.prefs[content] - C3 * u.fatigue)


def notification_fns() -> EnvFns:
    """Pure single-user functions of the notification environment."""

    def reset(key):
        k_e, k_p, key = jax.random.split(key, 3)
        u = UserState(engagement=jax.random.uniform(k_e, (), minval=0.2, maxval=0.8), fatigue=jnp.zeros(()),
                      prefs=jax.random.uniform(k_p, (NUM_TYPES,)), ema_send=jnp.zeros(()), ema_click=jnp.zeros(()),
                      ema_active=jnp.full((), 0.5), ema_ctr=jnp.full((NUM_TYPES,), 0.1), since_visit=jnp.zeros(()),
                      day=jnp.zeros(()), key=key)
        return u, observe(u)

    def step(u: UserState, action):
        action = jnp.asarray(action, jnp.int32)
        key, k_click, k_visit = jax.random.split(u.key, 3)
        sent = action > 0
        content = jnp.clip(action - 1, 0, NUM_TYPES - 1)
        click = jnp.logical_and(sent, jax.random.uniform(k_click) < click_probability(u, content)).astype(jnp.float32)
        fatigue = FATIGUE_DECAY * u.fatigue + sent
        overload = jnp.maximum(fatigue - FATIGUE_THRESHOLD, 0.0)
        engagement = jnp.clip(u.engagement + ENGAGE_GAIN * click - ENGAGE_LOSS * overload - ENGAGE_DECAY * (1 - click),
                              0.0, 1.0)
        active = (jax.random.uniform(k_visit) < jax.nn.sigmoid(V0 + V1 * engagement + 0.5 * click)).astype(jnp.float32)
        onehot = jax.nn.one_hot(content, NUM_TYPES) * sent
        ema_ctr = jnp.where(onehot > 0, EMA * u.ema_ctr + (1 - EMA) * click, u.ema_ctr)
        new = UserState(engagement=engagement, fatigue=fatigue, prefs=u.prefs,
                        ema_send=EMA * u.ema_send + (1 - EMA) * sent, ema_click=EMA * u.ema_click + (1 - EMA) * click,
                        ema_active=EMA * u.ema_active + (1 - EMA) * active, ema_ctr=ema_ctr,
                        since_visit=jnp.where(active > 0, 0.0, u.since_visit + 1), day=u.day + 1, key=key)
        return new, observe(new), click, jnp.zeros((), bool)

    spec = EnvSpec(name="notifications", observation_size=4 + NUM_TYPES + 1, action_size=NUM_TYPES + 1,
                   discrete=True, max_episode_steps=EPISODE_DAYS)
    return EnvFns(reset=reset, step=step, spec=spec)


def heuristic_policy(send_probability: float = 0.8, epsilon: float = 0.2):
    """The logging policy: most days, send the type with the best observed click-through (ε-random)."""

    def policy(obs, key):
        k_send, k_eps, k_rand = jax.random.split(key, 3)
        n = obs.shape[0]
        best = jnp.argmax(obs[:, 4:4 + NUM_TYPES], axis=-1) + 1
        action = jnp.where(jax.random.uniform(k_send, (n,)) < send_probability, best, 0)
        rand = jax.random.randint(k_rand, (n,), 0, NUM_TYPES + 1)
        return jnp.where(jax.random.uniform(k_eps, (n,)) < epsilon, rand, action)

    return policy
