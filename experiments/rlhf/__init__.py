"""A miniature RLHF pipeline: pre-train, SFT, reward model from ranked preferences, PPO with KL; RLAIF.

    python -m experiments.rlhf                 # the default size, about 10-15 min on 2 CPU cores
    python -m experiments.rlhf --size large    # a bigger model and longer stages, for a GPU

See `experiments/rlhf/pipeline.py` for the stages and the report.
"""
