"""Run presets: one place that says how big a run is.

- ``smoke``: tests and CI; seconds to a few minutes.
- ``default``: the README's ``make run`` on a 2-core laptop; every asset real, reduced sizes.
- ``paper``: the paper's scale (500 parallel envs, 25+ trials); for a GPU box or a cluster.

Each preset is a plain Dagster run-config dict (``{"ops": {asset_name: {"config": {...}}}}``). Assets add
their sections here as they gain ``Config`` classes; an asset without a section runs with its defaults.
"""

from __future__ import annotations

import copy
from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    # one recording round, one LH demo, a tiny policy trained for a moment: proves the graph, not the numbers
    "smoke": {"ops": {
        "pa_dataset": {"config": {"rounds": 1, "rrd_episodes_per_pa": 1}},
        "lh_demo": {"config": {"demos": 1, "max_tries": 8}},
        "bc_checkpoint": {"config": {"epochs": 2, "window": 2, "d_model": 32, "eval_episodes": 1, "eval_envs": 1,
                                     "val_fraction": 0.0}},
        "dappo_checkpoint": {"config": {"iterations": 1, "num_envs": 2, "rollout_steps": 24, "minibatch_size": 24,
                                        "eval_episodes": 1}},
    }},
    # every asset real at laptop size: enough demos per PA for retrieval and synthesis, 16 LH demos per task,
    # BC near its best validation loss (25 epochs: within ~25 % of the 50-epoch minimum on every task, half the
    # time), a few DA-PPO iterations on both cores, 25 evaluation episodes as in the paper
    "default": {"ops": {
        "pa_dataset": {"config": {"rounds": 6}},
        "lh_demo": {"config": {"demos": 16, "max_tries": 40}},
        "bc_checkpoint": {"config": {"epochs": 25, "window": 8, "d_model": 128, "lh_layers": 2, "threads": 2,
                                     "eval_episodes": 25, "eval_envs": 25, "dagger_rounds": 1,
                                     "dagger_stall_factors": [1.5, None],
                                     "dagger_oracles": ["plain", "grasps", "grasps+place"], "extra_seeds": [1, 2],
                                     "dagger_val_top": 3, "dagger_val_push_expert": True,
                                     # the tray's releases: left to the demos, with the releasing hand in view
                                     # (lh4; into lh2's drawer both hurt: README, "Gentle releases")
                                     "dagger_demo_releases": ["tray"], "release_hands": ["tray"]}},
        "dappo_checkpoint": {"config": {"iterations": 5, "num_envs": 8, "eval_episodes": 25, "eval_envs": 25,
                                        "val_episodes": 25}},
    }},
    # the paper's scale: 500 parallel envs (a GPU box: add --set dappo_checkpoint.device=cuda), 50 LH demos.
    # DA-PPO's minibatches of 4096 take a fifth of the default step: their clean gradients make Adam's first
    # steps (about lr per weight) add up, overshooting target_kl at 1e-5 (docs/experiments.md, "Larger batches
    # and a smaller step")
    "paper": {"ops": {
        "pa_dataset": {"config": {"rounds": 50, "workers": 8}},
        "lh_demo": {"config": {"demos": 50, "max_tries": 200}},
        "bc_checkpoint": {"config": {"epochs": 100, "d_model": 128, "window": 8, "eval_episodes": 25}},
        "dappo_checkpoint": {"config": {"iterations": 500, "num_envs": 500, "num_workers": 16, "eval_episodes": 25,
                                        "minibatch_size": 4096, "lr": 2e-6, "update_epochs": 4}},
    }},
}


def _with_baselines(ops: dict[str, Any], evaluation: dict[str, Any], check_episodes: int) -> dict[str, Any]:
    """`ops` plus the baselines' sections, copied from MAP-TCA's (the same demo count and training budget).

    The baselines' BC check is only a sanity check (`check_episodes`); their DA-PPO check runs the episodes of
    MAP-TCA's, which are `eval_report`'s seeds: on a seen task `eval_report` reads that result from the
    evaluation cache instead of running it again."""
    ops = copy.deepcopy(ops)
    ops["lh_teleop_dataset"] = copy.deepcopy(ops["lh_demo"])
    training = {"bc": ops["bc_checkpoint"]["config"], "dappo": ops["dappo_checkpoint"]["config"]}
    for name in ("tca_checkpoint", "damat_checkpoint"):
        ops[name] = {"config": copy.deepcopy(training)}
        ops[name]["config"]["bc"]["eval_episodes"] = check_episodes
        # DAgger (not in the paper) is MAP-TCA's only: the baselines train as published; it would double the
        # added training time (their config can switch it on: --set tca_checkpoint.bc.dagger_rounds=1)
        for field in ("dagger_rounds", "dagger_stall_factors", "dagger_oracles", "extra_seeds",
                      "dagger_val_ensembles", "dagger_val_ensemble_combine", "dagger_val_push_expert",
                      "dagger_demo_releases"):
            ops[name]["config"]["bc"].pop(field, None)
        # nor is the releasing hand in the VA frame: they see what the paper's policy sees
        ops[name]["config"]["bc"].pop("release_hands", None)
        # so is DA-PPO's validation against BC (with no DAgger validation in the cache, it would cost them two
        # evaluations a task): their DA-PPO policy is kept, as published
        ops[name]["config"]["dappo"].pop("val_episodes", None)
    ops["eval_report"] = {"config": evaluation}
    return ops


for _name, _evaluation, _checks in (("smoke", {"episodes": 2, "num_envs": 2, "record_episodes": 1}, 1),
                                    ("default", {"episodes": 25, "num_envs": 25, "record_episodes": 3}, 5),
                                    ("paper", {"episodes": 25, "num_envs": 25, "num_workers": 8, "record_episodes": 3},
                                     25)):
    PRESETS[_name]["ops"] = _with_baselines(PRESETS[_name]["ops"], _evaluation, _checks)


def run_config(preset: str) -> dict[str, Any]:
    """A fresh copy of the run config of `preset` (callers may edit it freely)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[preset])
