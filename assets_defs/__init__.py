"""Thin Dagster assets over the ``maptca`` library: assets, asset checks, resources, partitions, presets.

Imports go one way: ``pipelines -> assets_defs -> maptca``; nothing in ``maptca`` imports Dagster.
"""

from __future__ import annotations

from assets_defs.baselines import (damat_checkpoint, damat_checkpoint_loads, lh_teleop_dataset, lh_teleop_dataset_sound,
                                  tca_checkpoint, tca_checkpoint_loads)
from assets_defs.evaluation import daily_reevaluation, eval_report, reevaluation_job, table_ii
from assets_defs.lh_demo import lh_demo, lh_demo_sound, lh_demo_success_rate
from assets_defs.pa_dataset import pa_dataset, pa_dataset_integrity
from assets_defs.partitions import variant_partitions
from assets_defs.planner import lh_plan, lh_plan_valid, r_llm, r_llm_rises
from assets_defs.rag import d_rag
from assets_defs.resources import Storage
from assets_defs.scene import scene
from assets_defs.training import bc_checkpoint, bc_checkpoint_loads, dappo_checkpoint, dappo_checkpoint_loads

ALL_ASSETS = [scene, pa_dataset, d_rag, lh_plan, r_llm, lh_demo, bc_checkpoint, dappo_checkpoint, lh_teleop_dataset,
              tca_checkpoint, damat_checkpoint, eval_report, table_ii]
SCHEDULES = [daily_reevaluation]
JOBS = [reevaluation_job]
ALL_CHECKS = [pa_dataset_integrity, lh_plan_valid, r_llm_rises, lh_demo_sound, lh_demo_success_rate, bc_checkpoint_loads,
              dappo_checkpoint_loads, lh_teleop_dataset_sound, tca_checkpoint_loads, damat_checkpoint_loads]

__all__ = ["ALL_ASSETS", "ALL_CHECKS", "JOBS", "SCHEDULES", "damat_checkpoint", "eval_report", "lh_teleop_dataset", "table_ii", "tca_checkpoint", "Storage", "bc_checkpoint", "d_rag", "dappo_checkpoint", "lh_demo", "lh_demo_sound", "lh_demo_success_rate", "lh_plan", "lh_plan_valid", "pa_dataset",
           "pa_dataset_integrity", "r_llm", "r_llm_rises", "scene", "variant_partitions"]
