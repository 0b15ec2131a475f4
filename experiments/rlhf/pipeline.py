"""The RLHF pipeline on the ordered-digit-list task (envs/number_lists.py), stage by stage.

    python -m experiments.rlhf [--size small|medium|large] [--out runs/rlhf]

Stages (each in `<out>/<stage>/` with a progress bar, CSV metrics and an orbax checkpoint; a rerun
skips finished stages and resumes an interrupted one from its last checkpoint, where the flags the
stage depends on match its first run's, `STAGE_FLAGS`):
1. pretrain: next-token prediction on a generated corpus of prompts with random digit strings;
2. sft: fine-tuning on noisy demonstrations (loss on the response only);
3. preferences: k samples per prompt from the SFT model, ranked by a simulated human (Boltzmann-
   rational over the hidden true score, β = `--labeller-beta`), expanded into k(k-1)/2 pairs;
4. reward: a transformer reward model (initialised from SFT, scalar head at the last token) trained
   with the Bradley-Terry loss; held-out accuracy on pairs from unseen prompts, against the true score;
5. ppo: PPO against the frozen reward model with a per-token KL penalty to the frozen SFT model
   (fixed β, or adaptive with `--adaptive-kl`);
6. ppo-kl0: the same with β = 0 and six times the iterations, to show over-optimisation of the learned reward;
7. rlaif: an "AI labeller", a larger reward model trained on `--ai-label-factor` times more
   human-labelled pairs, ranks the same queries as stage 3; a reward model trained on its labels,
   then PPO as in stage 5. Its agreement with the hidden-score ordering is reported.
Finally every model's samples on held-out prompts are scored with the hidden true score (never
seen by any learner) and `<out>/report.md` plus PNG plots are written.
"""
from __future__ import annotations

import argparse
import functools
import os
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from agents import rlhf
from agents.transformer import Transformer, TransformerConfig, generate, init_params
from envs import number_lists as task
from envs.teachers import TeacherParams, teacher_rank
from rl_core import driver
from rl_core.losses import ranking_to_pairs
from rl_core.logging import atomic_path, save_figure, write_json, write_text

SIZES = {
    # model, and stage lengths: (pretrain, sft, reward, ppo) updates, prompts for preferences; sampling
    # runs in batches of `sample_batch` rows (one compiled sampler for every stage)
    "tiny": dict(layers=1, width=32, heads=2, pretrain=60, sft=40, reward=40, ppo=4, prompts=64, batch=32,
                 sample_batch=512),
    "small": dict(layers=2, width=128, heads=4, pretrain=1500, sft=400, reward=1000, ppo=150, prompts=1024, batch=64,
                  sample_batch=1024),
    "medium": dict(layers=4, width=256, heads=8, pretrain=4000, sft=1000, reward=1500, ppo=300, prompts=4096,
                   batch=128, sample_batch=2048),
    "large": dict(layers=6, width=512, heads=8, pretrain=10000, sft=2000, reward=3000, ppo=600, prompts=16384,
                  batch=256, sample_batch=4096),
}


# The flags each stage's result depends on, its upstream stages' included: a rerun restores a stage only where
# they match those its first run recorded (`<out>/<stage>/run_settings.json`), else a ValueError names them, so
# nothing is restored under other flags. To try other PPO flags on the same SFT model and reward model, copy
# pretrain/, sft/, preferences/ and reward/ into a new --out: their records match there, and PPO starts fresh.
_LM = ("size", "seed", "demos", "demo_noise")  # pretrain depends on the first two only; SFT on all four
_PREFS = _LM + ("k", "labeller_beta")
_PPO = ("kl_coef", "adaptive_kl", "kl_target", "ppo_lr")
_AI = _PREFS + ("ai_label_factor",)
STAGE_FLAGS = {"pretrain": ("size", "seed"), "sft": _LM, "preferences": _PREFS, "reward": _PREFS,
               "ppo": _PREFS + _PPO, "ppo-kl0": _PREFS + ("ppo_lr",), "ai-labeller-data": _AI, "ai-labeller": _AI,
               "ai-preferences": _AI, "reward-rlaif": _AI, "ppo-rlaif": _AI + _PPO}


def _atomic_npz(path: str, **arrays) -> None:
    with atomic_path(path) as tmp:
        np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})


def _load_npz(path: str) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: jnp.asarray(f[k]) for k in f.files}


class Pipeline:
    def __init__(self, args):
        self.args = args
        s = SIZES[args.size]
        self.size = s
        self.task = task.TaskConfig()
        self.model_config = TransformerConfig(vocab_size=task.VOCAB_SIZE, context=self.task.context,
                                              layers=s["layers"], width=s["width"], heads=s["heads"])
        self.model = Transformer(self.model_config)
        self.prefix_len = 1 + task.PROMPT_LEN
        os.makedirs(args.out, exist_ok=True)

    # ------------------------------------------------------------ helpers
    def prefixes(self, key, n):
        prompts = task.sample_prompts(key, n)
        return jnp.concatenate([jnp.full((n, 1), task.BOS, jnp.int32), prompts], axis=1)

    def sample(self, params, key, prefix, temperature=1.0):
        """Responses to every prefix row, generated `sample_batch` rows at a time (the last batch padded),
        so every stage's sampling runs one compiled program whatever its number of rows."""
        n, b = prefix.shape[0], self.size["sample_batch"]
        rows = -(-n // b) * b
        padded = jnp.concatenate([prefix, jnp.repeat(prefix[-1:], rows - n, axis=0)]) if rows > n else prefix
        gen = _sampler(self.model, self.task.max_response)
        out = [gen(params, jax.random.fold_in(key, i), padded[i * b:(i + 1) * b], temperature) for i in range(rows // b)]
        return jnp.concatenate(out)[:n]

    def true_scores(self, seqs):
        prompts, responses = task.split(seqs)
        return task.batch_true_score(prompts, responses)

    def stage_dir(self, name):
        return os.path.join(self.args.out, name)

    def stage_settings(self, name) -> dict:
        return {f: getattr(self.args, f) for f in STAGE_FLAGS[name]}

    def run_stage(self, name, step, carry, iterations, params_of, chunk=None):
        chunk = chunk or max(1, iterations // 10)
        iterations = chunk * (-(-iterations // chunk))
        res = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=chunk,
                                                          log_dir=self.stage_dir(name), resume=True,
                                                          progress=not self.args.no_progress, tensorboard=False,
                                                          settings=self.stage_settings(name),
                                                          settings_defaults=driver.flag_defaults(self.args)),
                         params_of=params_of)
        return res

    # ------------------------------------------------------------ stages 1-2: language modelling
    def lm_stage(self, name, init_params_, batch_fn, steps, lr, loss_from):
        tx = rlhf.make_lm_optimizer(lr, warmup=max(1, steps // 20), total=steps)
        carry = (rlhf.LMState(init_params_, tx.init(init_params_), jnp.zeros((), jnp.int32)),
                 jax.random.PRNGKey(zlib.crc32(name.encode()) + self.args.seed))

        def step(c):
            state, key = c
            key, k = jax.random.split(key)
            state, m = rlhf.lm_update(self.model, tx, state, batch_fn(k), loss_from)
            return (state, key), m
        res = self.run_stage(name, step, carry, steps, lambda c: c[0].params)
        return res.carry[0].params, res.history

    def pretrain(self):
        p0 = init_params(self.model, jax.random.PRNGKey(self.args.seed))
        return self.lm_stage("pretrain", p0, lambda k: task.pretraining_corpus(k, self.size["batch"], self.task),
                             self.size["pretrain"], 1e-3, 0)

    def sft(self, params):
        demos = task.demonstrations(jax.random.PRNGKey(self.args.seed + 1), self.args.demos, self.task,
                                    self.args.demo_noise)

        def batch(k):
            return demos[jax.random.randint(k, (self.size["batch"],), 0, demos.shape[0])]
        return self.lm_stage("sft", params, batch, self.size["sft"], 3e-4, self.prefix_len)

    # ------------------------------------------------------------ stage 3: preferences from rankings
    def preferences(self, sft_params, name="preferences", labeller=None, n_prompts=None, seed_offset=2):
        path = os.path.join(self.stage_dir(name), "pairs.npz")
        driver.check_or_record_settings(self.stage_dir(name), self.stage_settings(name),
                                        continuing=os.path.exists(path), defaults=driver.flag_defaults(self.args))
        if os.path.exists(path):
            return _load_npz(path)
        k = self.args.k
        n = n_prompts or self.size["prompts"]
        key = jax.random.PRNGKey(self.args.seed + seed_offset)
        k_pre, k_gen, k_rank, k_held = jax.random.split(key, 4)
        prefix = jnp.repeat(self.prefixes(k_pre, n), k, axis=0)  # k samples of every prompt
        seqs = self.sample(sft_params, k_gen, prefix).reshape(n, k, -1)
        hidden = self.true_scores(seqs.reshape(n * k, -1)).reshape(n, k)
        if labeller is None:  # the simulated human: Boltzmann-rational over the hidden score
            order = teacher_rank(k_rank, TeacherParams(beta=self.args.labeller_beta), hidden[..., None])
        else:
            order = jnp.argsort(-labeller(seqs.reshape(n * k, -1)).reshape(n, k), axis=-1).astype(jnp.int32)
        w, l = ranking_to_pairs(k)
        winners = jnp.take_along_axis(seqs, order[:, w, None], axis=1).reshape(-1, seqs.shape[-1])
        losers = jnp.take_along_axis(seqs, order[:, l, None], axis=1).reshape(-1, seqs.shape[-1])
        hw = jnp.take_along_axis(hidden, order[:, w], axis=1).reshape(-1)
        hl = jnp.take_along_axis(hidden, order[:, l], axis=1).reshape(-1)
        decided = hw != hl
        agreement = float(jnp.sum((hw > hl) & decided) / jnp.maximum(decided.sum(), 1))
        out = dict(winners=winners, losers=losers, hidden_w=hw, hidden_l=hl, agreement=jnp.asarray(agreement))
        _atomic_npz(path, **out)
        return {k_: jnp.asarray(v) for k_, v in out.items()}

    def heldout_pairs(self, sft_params):
        """Pairs from unseen prompts, ordered by the hidden score (ties dropped): the accuracy test set."""
        key = jax.random.PRNGKey(self.args.seed + 99)
        n, k = 256, self.args.k
        prefix = jnp.repeat(self.prefixes(key, n), k, axis=0)
        seqs = self.sample(sft_params, jax.random.fold_in(key, 1), prefix).reshape(n, k, -1)
        hidden = self.true_scores(seqs.reshape(n * k, -1)).reshape(n, k)
        w, l = ranking_to_pairs(k)
        a, b = seqs[:, w].reshape(-1, seqs.shape[-1]), seqs[:, l].reshape(-1, seqs.shape[-1])
        ha, hb = hidden[:, w].reshape(-1), hidden[:, l].reshape(-1)
        keep = np.asarray(ha != hb)
        better_a = np.asarray(ha > hb)[keep]
        a, b = np.asarray(a)[keep], np.asarray(b)[keep]
        return jnp.asarray(np.where(better_a[:, None], a, b)), jnp.asarray(np.where(better_a[:, None], b, a))

    # ------------------------------------------------------------ stage 4: the reward model
    def reward_model(self, init, pairs, name="reward", steps=None, model=None):
        model = model or self.model
        steps = steps or self.size["reward"]
        tx = rlhf.make_lm_optimizer(3e-4, warmup=max(1, steps // 20), total=steps)
        n = pairs["winners"].shape[0]
        # the pairs ride in the carry rather than in the step's closure, so stages with the same
        # number of pairs (reward and reward-rlaif) share one compiled program
        data = (pairs["winners"], pairs["losers"])
        carry = (rlhf.LMState(init, tx.init(init), jnp.zeros((), jnp.int32)), jax.random.PRNGKey(7), data)

        def step(c):
            state, key, (winners, losers) = c
            key, k = jax.random.split(key)
            i = jax.random.randint(k, (self.size["batch"],), 0, n)
            state, m = rlhf.rm_update(model, tx, state, winners[i], losers[i])
            return (state, key, (winners, losers)), m
        res = self.run_stage(name, step, carry, steps, lambda c: c[0].params)
        return res.carry[0].params, res.history

    def rm_accuracy(self, params, heldout, model=None):
        f = _scorer(model or self.model)
        return float((f(params, heldout[0]) > f(params, heldout[1])).mean())

    # ------------------------------------------------------------ stages 5-7: PPO
    def ppo(self, name, sft_params, rm_params, kl_coef, adaptive, iterations=None):
        ref = _scorer(self.model)(rm_params, self.sample(sft_params, jax.random.PRNGKey(5),
                                                         self.prefixes(jax.random.PRNGKey(6), 512)))
        # standardise the RM score on SFT samples; the reward model and its scale travel in the PPO
        # state, so the PPO stages of one shape share a compiled program
        scale = {"params": rm_params, "mu": ref.mean(), "sd": ref.std() + 1e-6}

        def reward_fn(rm, seqs):
            return (rlhf.reward_scores(self.model, rm["params"], seqs) - rm["mu"]) / rm["sd"]
        config = rlhf.PPOConfig(batch_size=self.size["batch"], adaptive_kl=adaptive, max_new=self.task.max_response)
        init, iteration = rlhf.make_ppo(self.model, reward_fn, self.prefixes, self.prefix_len, config)
        hp = rlhf.PPOHparams(lr=self.args.ppo_lr, kl_coef=kl_coef, kl_target=self.args.kl_target)
        carry = init(jax.random.PRNGKey(self.args.seed + 11), sft_params, hp, scale)

        def step(c):
            c, m, seqs = iteration(c)
            return c, {**m, "true_score": self.true_scores(seqs).mean()}
        # one chunk length for every PPO stage (the longer kl0 run included), so they share a program
        res = self.run_stage(name, step, carry, iterations or self.size["ppo"], lambda c: c.params,
                             chunk=max(1, self.size["ppo"] // 10))
        return res.carry.params, _read_csv(os.path.join(self.stage_dir(name), "metrics.csv"))

    def evaluate(self, params, n=512):
        seqs = self.sample(params, jax.random.PRNGKey(1234), self.prefixes(jax.random.PRNGKey(4321), n))
        s = self.true_scores(seqs)
        return {"true_score": float(s.mean()), "true_score_std_err": float(s.std() / np.sqrt(n)),
                "examples": [task.decode(x) for x in np.asarray(seqs[:6])]}


@functools.lru_cache(maxsize=4)
def _sampler(model: Transformer, max_new: int):
    """One jitted sampler per model, so every stage's sampling reuses the same compiled program."""
    return jax.jit(lambda p, k, x, t: generate(model, p, k, x, max_new, t))


@functools.lru_cache(maxsize=4)
def _scorer(model: Transformer):
    """One jitted reward-model scorer per model: `f(params, seqs) -> [B]`."""
    return jax.jit(lambda p, s: rlhf.reward_scores(model, p, s))


def _read_csv(path):
    import csv
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(f)]


def write_report(out, results, curves):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for name, rows in curves.items():
        if not rows:
            continue
        x = [r["step"] for r in rows]
        axes[0].plot(x, [r["rm_score"] for r in rows], label=name)
        axes[1].plot(x, [r["true_score"] for r in rows], label=name)
        axes[2].plot(x, [r["kl"] for r in rows], label=name)
    for ax, t in zip(axes, ("reward-model score (standardised)", "hidden true score", "KL to the SFT reference (nats)")):
        ax.set_title(t)
        ax.set_xlabel("PPO iteration")
    axes[0].legend()
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "ppo_curves.png"))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    names = [n for n in ("pretrained", "sft", "rlhf", "rlhf_kl0", "rlaif") if n in results["models"]]
    ax.bar(names, [results["models"][n]["true_score"] for n in names],
           yerr=[results["models"][n]["true_score_std_err"] for n in names])
    ax.set_ylabel("hidden true score of samples (held-out prompts)")
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "true_scores.png"))
    plt.close(fig)
    m = results["models"]
    lines = [f"# RLHF report ({results['size']} model, {results['device']})", "",
             "| model | hidden true score (mean ± s.e., 512 held-out prompts) | example samples |", "| --- | --- | --- |"]
    for n in names:
        ex = " ".join(f"`{e}`" for e in m[n]["examples"][:3])
        lines.append(f"| {n} | {m[n]['true_score']:.3f} ± {m[n]['true_score_std_err']:.3f} | {ex} |")
    lines += ["", f"Reward model held-out accuracy (pairs from unseen prompts, ordered by the hidden score): "
              f"human-label RM {results['rm_heldout_accuracy']:.3f}; RLAIF RM {results.get('rlaif_rm_heldout_accuracy', float('nan')):.3f}; "
              f"AI labeller {results.get('ai_labeller_heldout_accuracy', float('nan')):.3f}.",
              f"Label agreement with the hidden-score order: simulated human {results['human_label_agreement']:.3f}, "
              f"AI labeller {results.get('ai_label_agreement', float('nan')):.3f}.", ""]
    for name, rows in curves.items():
        if rows:
            first, last = rows[0], rows[-1]
            lines.append(f"- {name}: RM score {first['rm_score']:.2f} -> {last['rm_score']:.2f}, true score "
                         f"{first['true_score']:.3f} -> {last['true_score']:.3f}, KL {last['kl']:.2f} nats")
    lines += ["", "Targets:"] + results["checks"] + ["", "Plots: `ppo_curves.png`, `true_scores.png`."]
    write_text(os.path.join(out, "report.md"), "\n".join(lines) + "\n")
    return "\n".join(lines)


def checks(results, curves):
    m = results["models"]
    out = []
    if "rlhf" in m and "sft" in m:
        gain = m["rlhf"]["true_score"] - m["sft"]["true_score"]
        se = np.hypot(m["rlhf"]["true_score_std_err"], m["sft"]["true_score_std_err"])
        kl = curves["rlhf"][-1]["kl"] if curves.get("rlhf") else float("nan")
        out.append(f"- {'PASS' if gain > 3 * se else 'FAIL'} RLHF raises the true score above SFT: "
                   f"{m['sft']['true_score']:.3f} -> {m['rlhf']['true_score']:.3f} (+{gain:.3f}, 3 s.e. = {3 * se:.3f}) "
                   f"at a KL of {kl:.2f} nats")
    if curves.get("rlhf_kl0"):
        rows = curves["rlhf_kl0"]
        k = max(1, len(rows) // 5)
        peak = max(range(len(rows)), key=lambda i: rows[i]["true_score"])
        rm_rises = np.mean([r["rm_score"] for r in rows[-k:]]) > np.mean([r["rm_score"] for r in rows[:k]])
        tail = np.mean([r["true_score"] for r in rows[-k:]])
        true_falls = tail < rows[peak]["true_score"] - 0.01
        below_kl = m["rlhf_kl0"]["true_score"] < m.get("rlhf", {}).get("true_score", -1)
        verdict = "PASS" if rm_rises and true_falls else "PARTIAL" if rm_rises and below_kl else "FAIL"
        out.append(f"- {verdict} KL-0 over-optimisation: RM score {rows[0]['rm_score']:.2f} -> {rows[-1]['rm_score']:.2f} "
                   f"({'rises' if rm_rises else 'does not rise'}); true score peaks at {rows[peak]['true_score']:.3f} "
                   f"(iteration {int(rows[peak]['step'])}) and averages {tail:.3f} over the last {k} logged chunks "
                   f"({'falls' if true_falls else 'does not fall'}); final samples {m['rlhf_kl0']['true_score']:.3f} "
                   f"vs {m.get('rlhf', {}).get('true_score', float('nan')):.3f} with the KL penalty")
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="small", choices=list(SIZES))
    p.add_argument("--out", default="runs/rlhf")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demos", type=int, default=2000)
    p.add_argument("--demo-noise", type=float, default=0.3)
    p.add_argument("--k", type=int, default=4, help="samples ranked per prompt")
    p.add_argument("--labeller-beta", type=float, default=20.0, help="rationality of the simulated human")
    p.add_argument("--kl-coef", type=float, default=0.05)
    p.add_argument("--adaptive-kl", action="store_true")
    p.add_argument("--kl-target", type=float, default=4.0)
    p.add_argument("--ppo-lr", type=float, default=3e-5)
    p.add_argument("--ai-label-factor", type=int, default=4)
    p.add_argument("--stages", nargs="+", default=["rlhf", "kl0", "rlaif"], choices=["rlhf", "kl0", "rlaif"])
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.k < 2:
        p.error("--k must be at least 2 (a ranking of one sample has no pairs)")
    driver.check_flags(p, args, at_least={"demos": 1, "labeller_beta": 0, "kl_coef": 0, "kl_target": 0,
                                          "ai_label_factor": 1}, positive=("ppo_lr",),
                       within={"demo_noise": (0.0, 1.0)})  # a probability, checked before pretraining
    t0 = time.time()
    pl = Pipeline(args)
    results = {"size": args.size, "device": jax.devices()[0].device_kind, "models": {}}
    pre, _ = pl.pretrain()
    results["models"]["pretrained"] = pl.evaluate(pre)
    sft, _ = pl.sft(pre)
    results["models"]["sft"] = pl.evaluate(sft)
    pairs = pl.preferences(sft)
    results["human_label_agreement"] = float(pairs["agreement"])
    held = pl.heldout_pairs(sft)
    rm, _ = pl.reward_model(sft, pairs)
    results["rm_heldout_accuracy"] = pl.rm_accuracy(rm, held)
    curves = {}
    if "rlhf" in args.stages:
        pol, curves["rlhf"] = pl.ppo("ppo", sft, rm, args.kl_coef, args.adaptive_kl)
        results["models"]["rlhf"] = pl.evaluate(pol)
    if "kl0" in args.stages:
        # six times the iterations: over-optimisation needs optimisation pressure to show
        pol0, curves["rlhf_kl0"] = pl.ppo("ppo-kl0", sft, rm, 0.0, False, iterations=6 * pl.size["ppo"])
        results["models"]["rlhf_kl0"] = pl.evaluate(pol0)
    if "rlaif" in args.stages:
        # the AI labeller: a larger reward model trained on more human-labelled pairs
        big_cfg = pl.model_config._replace(layers=pl.model_config.layers + 2)
        big = Transformer(big_cfg)
        many = pl.preferences(sft, "ai-labeller-data", n_prompts=args.ai_label_factor * pl.size["prompts"],
                              seed_offset=3)
        big_init = init_params(big, jax.random.PRNGKey(args.seed + 21))
        big_params, _ = pl.reward_model(big_init, many, "ai-labeller", model=big)
        results["ai_labeller_heldout_accuracy"] = pl.rm_accuracy(big_params, held, big)
        labeller = jax.jit(lambda s: rlhf.reward_scores(big, big_params, s))
        ai_pairs = pl.preferences(sft, "ai-preferences", labeller=labeller)  # same prompts and samples as stage 3
        results["ai_label_agreement"] = float(ai_pairs["agreement"])
        rm_ai, _ = pl.reward_model(sft, ai_pairs, "reward-rlaif")
        results["rlaif_rm_heldout_accuracy"] = pl.rm_accuracy(rm_ai, held)
        pol_ai, curves["rlaif"] = pl.ppo("ppo-rlaif", sft, rm_ai, args.kl_coef, args.adaptive_kl)
        results["models"]["rlaif"] = pl.evaluate(pol_ai)
    results["checks"] = checks(results, curves)
    results["seconds"] = time.time() - t0
    write_json(os.path.join(args.out, "results.json"), {**results, "curves": curves})
    print(write_report(args.out, results, curves))
    print(f"done in {results['seconds']:.0f}s")
    return results
