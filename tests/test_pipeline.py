"""The Dagster layer: definitions load, the scene asset materializes, run_main is incremental."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from dagster import DagsterInstance, Definitions, materialize

from assets_defs import Storage
from assets_defs.code_version import code_version_of
from assets_defs.partitions import task_partitions, variant_partitions
from assets_defs.presets import PRESETS, run_config
from assets_defs.scene import MJB_NAME, XML_NAME, scene
from maptca.sim.robot import NUM_ACTUATORS
from maptca.sim.tasks import VARIANTS
from pipelines import run_main
from pipelines.definitions import defs


def test_definitions_load():
    Definitions.validate_loadable(defs)
    assert defs.resolve_job_def("main_job").partitions_def is not None
    assert set(scene.partitions_def.get_partition_keys()) == set(VARIANTS)


def test_presets_selectable():
    for name in ("smoke", "default", "paper"):
        assert isinstance(run_config(name), dict)
    run_config("smoke")["ops"]["x"] = 1
    assert "x" not in PRESETS["smoke"]["ops"]
    with pytest.raises(ValueError, match="'huge'.*smoke"):
        run_config("huge")


def test_the_default_checks_run_eval_reports_episodes_so_it_reads_them_from_the_cache():
    """MAP-TCA's and the baselines' DA-PPO checks evaluate the policy eval_report evaluates, on its seeds: the
    same episodes and first seed are one evaluation, read from the cache (a smaller check would be run twice)."""
    ops = run_config("default")["ops"]
    report = {"episodes": 25, "seed": 20_000, **ops["eval_report"]["config"]}
    for name, section in (("dappo_checkpoint", ops["dappo_checkpoint"]["config"]),
                          ("tca_checkpoint", ops["tca_checkpoint"]["config"]["dappo"]),
                          ("damat_checkpoint", ops["damat_checkpoint"]["config"]["dappo"])):
        assert section["eval_episodes"] == report["episodes"], name
        assert section.get("eval_seed", 20_000) == report["seed"], name
    assert ops["tca_checkpoint"]["config"]["bc"]["eval_episodes"] == 5   # the baselines' BC check: a sanity check


def test_dagger_is_map_tcas_at_the_default_preset_and_the_baselines_train_as_published():
    from assets_defs.baselines import BaselineCheckpointConfig
    from assets_defs.training import BCCheckpointConfig

    from assets_defs.training import bc_settings, dagger_settings, dagger_trainings

    ops = run_config("default")["ops"]
    bc = BCCheckpointConfig(**ops["bc_checkpoint"]["config"])
    # a capped and an uncapped chain per oracle (plain, with grasp labels, and placing as well), the validation
    # picking among them and BC
    dagger = dagger_settings(bc)
    assert bc.dagger_rounds == 1 and dagger.chains == [(cap, oracle) for oracle in ("plain", "grasps", "grasps+place")
                                                       for cap in (1.5, None)]
    # and the kept chain (where BC is kept, the best one) again at seeds 1 and 2: BC and its round at each; then
    # the push expert's BC
    assert bc.extra_seeds == [1, 2] and dagger.val_push_expert and dagger_trainings(bc) == 7 + 2 * 2 + 1
    # the tray's releases (lh4's) are left to the demos, with the releasing hand in the VA frame; the drawer's not
    assert dagger.demo_releases == ("tray",) and bc_settings(bc)[1]["release_hands"] == ["tray"]
    with pytest.raises(ValueError, match=r"bc_checkpoint.release_hands must name containers .*; got \['bowl'\]"):
        BCCheckpointConfig(release_hands=["bowl"])
    for name in ("tca_checkpoint", "damat_checkpoint"):
        baseline = BaselineCheckpointConfig(**ops[name]["config"]).bc
        assert baseline.dagger_rounds == 0 and baseline.extra_seeds == [] and dagger_trainings(baseline) == 1, name
        assert not dagger_settings(baseline).val_push_expert, name
        assert dagger_settings(baseline).chains == [(1.5, "plain")], name
        assert dagger_settings(baseline).demo_releases == () and bc_settings(baseline)[1]["release_hands"] == [], name
    assert BCCheckpointConfig(**run_config("smoke")["ops"]["bc_checkpoint"]["config"]).dagger_rounds == 0


@pytest.mark.parametrize("kwargs", [{}, {"horizon_factor": 1.5, "horizon": 300}])
def test_training_task_data_needs_exactly_one_of_its_horizon_or_its_factor(kwargs):
    from assets_defs.training import _task_data

    with pytest.raises(ValueError, match="horizon_factor or horizon"):
        _task_data(Storage(), "lh1", **kwargs)


def test_dappo_validates_against_bc_for_map_tca_at_the_default_preset_only():
    from assets_defs.baselines import BaselineCheckpointConfig
    from assets_defs.resources import Storage
    from assets_defs.training import (VAL_SEED, BCCheckpointConfig, DAPPOCheckpointConfig, dagger_settings,
                                      dappo_validation)

    ops = run_config("default")["ops"]
    config = DAPPOCheckpointConfig(**ops["dappo_checkpoint"]["config"])
    validation = dappo_validation(config, Storage(root="/nonexistent"))
    # DAgger's validation scenes: BC's scores on them are in the evaluation cache
    assert (validation.episodes, validation.seed0) == (25, VAL_SEED)
    assert dagger_settings(BCCheckpointConfig(**ops["bc_checkpoint"]["config"])).val_seed0 == VAL_SEED
    for name in ("tca_checkpoint", "damat_checkpoint"):
        assert BaselineCheckpointConfig(**ops[name]["config"]).dappo.val_episodes == 0, name
    assert DAPPOCheckpointConfig(**run_config("smoke")["ops"]["dappo_checkpoint"]["config"]).val_episodes == 0


def test_the_paper_presets_large_minibatches_take_the_smaller_step():
    """Minibatches of 4096 at the default lr (1e-5) overshot target_kl twelvefold on the first actor update
    (docs/experiments.md, "Larger batches and a smaller step"); the paper preset and its baselines learn at 2e-6."""
    from assets_defs.baselines import BaselineCheckpointConfig
    from assets_defs.training import DAPPOCheckpointConfig

    ops = run_config("paper")["ops"]
    sections = {"dappo_checkpoint": DAPPOCheckpointConfig(**ops["dappo_checkpoint"]["config"]),
                **{n: BaselineCheckpointConfig(**ops[n]["config"]).dappo for n in ("tca_checkpoint", "damat_checkpoint")}}
    for name, dappo in sections.items():
        assert (dappo.minibatch_size, dappo.lr, dappo.update_epochs) == (4096, 2e-6, 4), name
    default = DAPPOCheckpointConfig(**run_config("default")["ops"]["dappo_checkpoint"]["config"])
    assert (default.minibatch_size, default.lr) == (512, 1e-5)


def test_storage_writes_atomically(tmp_path):
    storage = Storage(root=str(tmp_path))
    with storage.atomic_dir("a", "b") as tmp:
        (tmp / "f.txt").write_text("good")
    with pytest.raises(RuntimeError):
        with storage.atomic_dir("a", "b") as tmp:
            (tmp / "f.txt").write_text("half")
            raise RuntimeError("interrupted")
    assert (storage.path("a", "b") / "f.txt").read_text() == "good"
    with storage.atomic_dir("a", "b") as tmp:
        (tmp / "f.txt").write_text("new")
    assert (storage.path("a", "b") / "f.txt").read_text() == "new"
    assert [p.name for p in storage.path("a").iterdir()] == ["b"]


def test_code_version_tracks_sources():
    v = code_version_of("maptca.sim.scene", extra_files=["robot_models/*.xml"])
    assert v == code_version_of("maptca.sim.scene", extra_files=["robot_models/*.xml"]) and len(v) == 12
    assert v != code_version_of("maptca.sim.scene")
    with pytest.raises(ValueError, match="nothing_here"):
        code_version_of("maptca.sim.scene", extra_files=["nothing_here/*.xml"])


def test_a_code_version_counts_the_modules_its_modules_import_through_others(tmp_path, monkeypatch):
    from maptca import sources
    from maptca.sources import module_closure

    from assets_defs.training import BC_MODULES, DAPPO_MODULES

    # the training assets' versions follow DAgger's rollouts into the simulation and the inference they run
    closure = module_closure(*BC_MODULES)
    assert {"maptca.train.oracle", "maptca.train.selection", "maptca.sim.env", "maptca.sim.task_space",
            "maptca.policy.inference"} <= closure
    assert all(m.split(".")[0] == "maptca" for m in closure)   # its own package only
    # and no further: BC's version is not DA-PPO's code, nor DA-PPO's BC's and DAgger's
    assert "maptca.train.dappo" not in closure
    assert not module_closure(*DAPPO_MODULES) & {"maptca.train.bc", "maptca.train.dagger", "maptca.train.selection"}
    # a package of three modules: a imports b in a function, b imports c's attribute; d is imported by no one
    pkg = tmp_path / "cvpkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("def f():\n    from cvpkg.sub import b\n    return b\n")
    (pkg / "sub" / "b.py").write_text("import os\nfrom cvpkg.c import VALUE\n")
    (pkg / "c.py").write_text("VALUE = 1\n")
    (pkg / "d.py").write_text("X = 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert module_closure("cvpkg.a") == {"cvpkg.a", "cvpkg.sub.b", "cvpkg.c"}
    before = code_version_of("cvpkg.a")
    (pkg / "d.py").write_text("X = 1\n")
    assert code_version_of("cvpkg.a") == before   # not imported: not counted
    (pkg / "c.py").write_text("VALUE = 2\n")
    assert code_version_of("cvpkg.a") != before   # two imports away
    (pkg / "sub" / "b.py").write_text("import os\nfrom cvpkg.c import VALUE\nfrom cvpkg import d\n")
    sources.imported_modules.cache_clear()    # (read once per process: the assets' versions are fixed)
    assert module_closure("cvpkg.a") == {"cvpkg.a", "cvpkg.sub.b", "cvpkg.c", "cvpkg.d"}


def test_every_assets_code_version_covers_the_library_code_its_function_runs():
    from assets_defs.code_version import VERSION_MODULES
    from maptca.sources import called_modules, module_closure

    gaps = {}
    for asset_def in defs.assets:
        fn = asset_def.op.compute_fn.decorated_fn
        (version,) = set(asset_def.code_versions_by_key.values())
        runs = called_modules(fn.__module__, fn.__name__, "maptca")
        assert runs, f"{asset_def.key}: no library code found"
        gaps[asset_def.key.to_user_string()] = sorted(runs - module_closure(*VERSION_MODULES[version]))
    assert not any(gaps.values()), {k: v for k, v in gaps.items() if v}


def test_called_modules_follows_what_a_function_runs_and_nothing_else(tmp_path, monkeypatch):
    from maptca.sources import called_modules

    lib, app = tmp_path / "cmlib", tmp_path / "cmapp"
    for pkg in (lib, app):
        pkg.mkdir()
        (pkg / "__init__.py").write_text("")
    for name in "abcdef":
        (lib / f"{name}.py").write_text("VALUE = 1\n")
    (app / "helpers.py").write_text("def helper():\n    from cmlib import b\n    return b\n"
                                    "def not_called():\n    from cmlib import f\n")
    (app / "other.py").write_text("from cmlib import e\ndef upstream():\n    return e.VALUE\n")
    (app / "assets.py").write_text(
        "from cmlib.c import VALUE\nfrom cmlib import d\nfrom cmapp.helpers import helper, not_called\n"
        "from cmapp.other import upstream\n"
        "def local():\n    import cmlib.a\n"
        "@decorate(deps=[upstream])\n"
        "def asset_fn(x: d.Typed) -> d.Typed:\n    helper()\n    local()\n    print(upstream.key, not_called)\n"
        "    return VALUE\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # its helpers' imports, in its own module and another, and the names it reads; not an annotation's module,
    # nor a decorator's upstream asset, nor a helper it names without calling
    assert called_modules("cmapp.assets", "asset_fn", "cmlib") == {"cmlib.a", "cmlib.b", "cmlib.c"}


@pytest.mark.parametrize("partition", ["lh1", "lh1_unseen"])
def test_scene_materializes(tmp_path, partition):
    storage = Storage(root=str(tmp_path / "out"))
    result = materialize([scene], instance=DagsterInstance.ephemeral(), partition_key=partition,
                         resources={"storage": storage})
    assert result.success
    (event,) = result.get_asset_materialization_events()
    meta = event.materialization.metadata
    assert meta["nu"].value == NUM_ACTUATORS
    assert meta["objects"].value == list(VARIANTS[partition][1])
    out = storage.path("scene", partition)
    model = mujoco.MjModel.from_binary_path(str(out / MJB_NAME))
    assert model.nu == NUM_ACTUATORS
    # The flattened XML is the same scene as the MJB (same objects in the slots).
    from_xml = mujoco.MjModel.from_xml_path(str(out / XML_NAME))
    assert (from_xml.nq, from_xml.ngeom, from_xml.nu) == (model.nq, model.ngeom, model.nu)
    np.testing.assert_allclose(from_xml.geom_size, model.geom_size)
    np.testing.assert_allclose(from_xml.body_mass, model.body_mass)
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temp folders left behind"


def test_run_main_rejects_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "home"))
    with pytest.raises(ValueError, match="'lh9'"):
        run_main.run("smoke", ["lh9"], output_root=str(tmp_path / "out"))
    with pytest.raises(ValueError, match="'nothing'"):
        run_main.run("smoke", ["lh1"], output_root=str(tmp_path / "out"), overrides=["nothing.rounds=2"])
    with pytest.raises(ValueError, match="asset.field=value"):
        run_main.run("smoke", ["lh1"], output_root=str(tmp_path / "out"), overrides=["rounds=2"])
    # bad values of known fields, nested sections included, and unknown fields: rejected before any work starts,
    # naming the asset, the field and the value
    for override, message in (("eval_report.episodes=-1", r"eval_report config rejected: episodes = -1"),
                              ("lh_plan.backend=gpt9", r"lh_plan config rejected: backend = 'gpt9'"),
                              ("tca_checkpoint.bc.epochs=0", r"tca_checkpoint config rejected: bc.epochs = 0"),
                              ("dappo_checkpoint.device=cuda:7", r"device = 'cuda:7'"),
                              ("lh_demo.demoz=3", r"lh_demo: unknown config fields \['demoz'\]")):
        with pytest.raises(ValueError, match=message):
            run_main.run("smoke", ["lh1"], output_root=str(tmp_path / "out"), overrides=[override])
    with pytest.raises(ValueError, match="unknown assets \\['evaluation'\\]"):
        run_main.run("smoke", ["lh1"], output_root=str(tmp_path / "out"), only=["evaluation"])
    assert not (tmp_path / "out").exists() and not (tmp_path / "home").exists()


def test_stages_follow_dependencies():
    order = [k.to_user_string() for _, keys in run_main.stages() for k in keys]
    assert order.index("scene") < order.index("lh_plan") and order.index("d_rag") < order.index("lh_plan")
    assert [p for p, _ in run_main.stages()][:2] == [variant_partitions, None]
    # the baselines (seen tasks) train before the evaluation that reads them, which comes before table_ii
    for early, late in (("lh_teleop_dataset", "tca_checkpoint"), ("tca_checkpoint", "eval_report"),
                        ("damat_checkpoint", "eval_report"), ("dappo_checkpoint", "eval_report"),
                        ("eval_report", "table_ii")):
        assert order.index(early) < order.index(late)


def test_stage_partitions_map_variants_to_seen_tasks():
    assert run_main.stage_partitions(None, ["lh1"]) == [None]
    assert run_main.stage_partitions(variant_partitions, ["lh1_unseen", "lh3"]) == ["lh3", "lh1_unseen"]
    # an unseen variant needs the baselines of its seen task (evaluated there without retraining)
    assert run_main.stage_partitions(task_partitions, ["lh1_unseen", "lh3"]) == ["lh1", "lh3"]
