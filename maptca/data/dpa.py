"""The DPA on disk: a LeRobot v3.0 dataset of PA demonstrations plus the DPA's own metadata beside it.

Layout (``root`` is the dataset folder, e.g. ``datasets/maptca/dpa``)::

    root/data/..., root/meta/info.json, stats.json, tasks.parquet, episodes/...   lerobot's own files
    root/meta/dpa.json              per-PA sparse reward and success conditions, counts, failures, config
    root/meta/dpa_episodes.parquet  per episode: PA, arm, object, target, scene, seed, success, duration

Only successful demonstrations are written; failures are counted per PA and arm in ``dpa.json``. The whole
folder is written under a temp name and renamed into place, so a reader never sees a half-written dataset.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from maptca.data.features import (ACTION, ACTION_TASK_SPACE, DONE, OBS_ENV_STATE, OBS_IMAGE, OBS_STATE, REWARD,
                                  dpa_features)
from maptca.data.pa_specs import pa_specs
from maptca.data.recorder import PADemo
from maptca.io_utils import atomic_dir
from maptca.torch_compat import ensure_torchvision_importable

log = logging.getLogger(__name__)

DPA_META, DPA_EPISODES = "meta/dpa.json", "meta/dpa_episodes.parquet"
ROBOT_TYPE = "ur3_allegro_bimanual"
FORMAT = "maptca-dpa/1"


@dataclass
class DPASummary:
    """What a write produced: counts per (PA, arm) and the totals."""

    root: str
    episodes: dict[str, dict[str, int]] = field(default_factory=dict)   # "pa/arm" -> episodes written
    frames: dict[str, dict[str, int]] = field(default_factory=dict)
    failures: dict[str, dict[str, int]] = field(default_factory=dict)
    total_episodes: int = 0
    total_frames: int = 0
    total_failures: int = 0


def _nested(counter: Counter) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for (p, arm), n in sorted(counter.items()):
        out.setdefault(p, {})[arm] = int(n)
    return out


def write_dpa(demos: Iterable[PADemo], root: str | Path, repo_id: str, fps: int,
              image_shape: tuple[int, int, int] | None = None, config: dict | None = None) -> DPASummary:
    """Writes the successful demos of `demos` as the LeRobot dataset at `root` (replacing it atomically).

    Args:
        demos: PA demonstrations in the order they should be stored (failed ones are counted, not stored).
        root: the dataset folder (created; an existing one is replaced only once the new one is complete).
        repo_id: the dataset's label (no network is used).
        fps: control rate of the demos.
        image_shape: (H, W, 3) when the demos carry camera images.
        config: the settings that produced the demos, stored in ``meta/dpa.json``.
    """
    root = Path(root).resolve()
    episodes, frames, failures = Counter(), Counter(), Counter()
    rows = []
    with new_lerobot_dataset(root, repo_id, fps, dpa_features(image_shape)) as (ds, out):
        try:
            for demo in demos:
                key = (demo.pa, demo.arm)
                if not demo.success:
                    failures[key] += 1
                    continue
                _add_episode(ds, demo, image_shape is not None)
                rows.append(_episode_row(len(rows), demo, fps))
                episodes[key] += 1
                frames[key] += demo.length
        finally:
            ds.finalize()
        if not rows:
            raise ValueError(f"no successful demonstration to write ({sum(failures.values())} failed)")
        pq.write_table(pa.Table.from_pylist(rows), out / DPA_EPISODES)
        summary = DPASummary(str(root), _nested(episodes), _nested(frames), _nested(failures),
                             len(rows), int(sum(frames.values())), int(sum(failures.values())))
        # no absolute path in the files: the same demos written elsewhere are the same bytes (and content hash)
        counts = {k: v for k, v in asdict(summary).items() if k != "root"}
        meta = {"format": FORMAT, "repo_id": repo_id, "fps": fps, "pa_specs": pa_specs(),
                "summary": counts, "config": config or {}}
        (out / DPA_META).write_text(json.dumps(meta, indent=1, default=str))
    log.info("DPA: %d episodes, %d frames, %d failed demos -> %s", summary.total_episodes, summary.total_frames,
             summary.total_failures, root)
    return summary


@contextmanager
def new_lerobot_dataset(root: Path, repo_id: str, fps: int, features: dict) -> Iterator[tuple]:
    """Yields (a new ``LeRobotDataset``, the folder it writes to) for a dataset that will replace `root` whole.

    It is written in a temp folder beside `root` (with lerobot's per-episode chatter silenced and its two slow
    steps replaced, see below); when the body returns (after ``finalize()`` and any extra metadata files), the
    finished dataset is swapped in for `root`; if it raises, `root` is untouched.
    """
    ensure_torchvision_importable()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with atomic_dir(root) as tmp, quiet_lerobot(), faster_lerobot_writes():
        out = tmp / "ds"   # lerobot creates the dataset folder itself and refuses an existing one
        ds = LeRobotDataset.create(repo_id, fps, root=out, features=features, robot_type=ROBOT_TYPE, use_videos=False)
        yield ds, out
        # the finished dataset becomes the temp folder's content, then the whole folder is swapped in
        for p in out.iterdir():
            p.rename(tmp / p.name)
        out.rmdir()


@contextmanager
def quiet_lerobot() -> Iterator[None]:
    """Silences what lerobot prints per episode (a datasets progress bar, two harmless conversion warnings): the
    recording shows its own progress."""
    import datasets

    was_enabled = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)
            # datasets turns each (1,)-shaped reward/done into a scalar column value
            warnings.filterwarnings("ignore", message="Conversion of an array with ndim > 0", category=DeprecationWarning)
            yield
    finally:
        if was_enabled:
            datasets.enable_progress_bars()


@contextmanager
def faster_lerobot_writes() -> Iterator[None]:
    """Two per-episode costs of lerobot 0.4.4's ``save_episode`` that outweighed simulating the frames:

    - ``embed_images`` runs a per-row ``datasets.map`` (~2 ms a frame) even when the dataset has no image
      feature and the map changes nothing: skipped for episodes without image columns.
    - ``compute_episode_stats`` takes quantiles from a Python loop over histograms of every dimension, and the
      variance as E[x^2] - E[x]^2 in float32 (digits lost for a nearly constant joint far from zero): numeric
      features get the same statistics (min, max, mean, std, count, q01..q99) computed exactly and vectorised
      in float64 (`exact_episode_stats`); images keep lerobot's own path.
    """
    import datasets
    from lerobot.datasets import lerobot_dataset

    original_embed, original_stats = lerobot_dataset.embed_images, lerobot_dataset.compute_episode_stats

    def embed_images(dataset):
        if any(isinstance(f, datasets.Image) for f in dataset.features.values()):
            return original_embed(dataset)
        return dataset

    def compute_episode_stats(episode_data, features, quantile_list=None):
        visual = {k: v for k, v in episode_data.items() if features[k]["dtype"] in ("image", "video")}
        stats = original_stats(visual, features, quantile_list) if visual else {}
        numeric = {k: v for k, v in episode_data.items() if k not in visual and features[k]["dtype"] != "string"}
        stats.update(exact_episode_stats(numeric, quantile_list))
        return stats

    lerobot_dataset.embed_images, lerobot_dataset.compute_episode_stats = embed_images, compute_episode_stats
    try:
        yield
    finally:
        lerobot_dataset.embed_images, lerobot_dataset.compute_episode_stats = original_embed, original_stats


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)   # lerobot's default quantiles, stored as q01 .. q99


def exact_episode_stats(episode_data: dict[str, np.ndarray], quantile_list=None) -> dict[str, dict[str, np.ndarray]]:
    """Per numeric feature of one episode: min, max, mean, std, count and quantiles over frames, in float64,
    shaped as lerobot stores them ((D,) per feature, count (1,))."""
    quantiles = QUANTILES if quantile_list is None else tuple(quantile_list)
    out = {}
    for key, data in episode_data.items():
        x = np.asarray(data, dtype=np.float64)
        x2 = x.reshape(len(x), -1)   # (T, D); a 1-d column is one dimension
        st = {"min": x2.min(0), "max": x2.max(0), "mean": x2.mean(0), "std": x2.std(0), "count": np.array([len(x)])}
        for q, v in zip(quantiles, np.quantile(x2, quantiles, axis=0)):
            st[f"q{int(q * 100):02d}"] = v
        out[key] = st
    return out


def _add_episode(ds, demo: PADemo, with_images: bool) -> None:
    state = demo.state.astype(np.float32)
    env_state = demo.environment_state.astype(np.float32)
    action = demo.action.astype(np.float32)
    command = demo.command.astype(np.float32)
    reward = demo.reward.astype(np.float32)
    last = demo.length - 1
    for t in range(demo.length):
        frame = {OBS_STATE: state[t], OBS_ENV_STATE: env_state[t], ACTION: action[t], ACTION_TASK_SPACE: command[t],
                 REWARD: reward[t:t + 1], DONE: np.array([t == last]), "task": demo.language}
        if with_images:
            frame[OBS_IMAGE] = demo.images[t]
        ds.add_frame(frame)
    ds.save_episode()


def _episode_row(index: int, demo: PADemo, fps: int) -> dict:
    return {"episode_index": index, "pa": demo.pa, "arm": demo.arm, "body": demo.body, "object": demo.object,
            "target": demo.target, "task": demo.task, "session": demo.session, "seed": demo.seed,
            "success": demo.success, "length": demo.length, "duration_s": demo.length / fps,
            "language": demo.language, "start_frame": demo.start_frame,
            "reward_steps": int(np.count_nonzero(demo.reward))}


def read_dpa_meta(root: str | Path) -> tuple[dict, list[dict]]:
    """(``dpa.json`` contents, per-episode rows) of the DPA at `root`."""
    root = Path(root)
    meta_path, ep_path = root / DPA_META, root / DPA_EPISODES
    for p in (meta_path, ep_path):
        if not p.exists():
            raise FileNotFoundError(f"{p} is missing: {root} is not a DPA dataset (or was not completely written)")
    return json.loads(meta_path.read_text()), pq.read_table(ep_path).to_pylist()


def load_lerobot(root: str | Path, repo_id: str | None = None):
    """The LeRobot dataset at `root`, offline (`repo_id` is only a label; default from the folder name)."""
    ensure_torchvision_importable()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id or f"local/{Path(root).name}", root=Path(root))


def read_columns(dataset, *names: str) -> dict[str, np.ndarray]:
    """The named features of every frame of a ``LeRobotDataset``, one array (frames, ...) each, read in one
    batch: indexing a numpy-formatted ``hf_dataset`` by column formats it row by row (9 s for one LH_demo)."""
    return dataset.hf_dataset.select_columns(list(names)).with_format("numpy")[:]


def load_dpa(root: str | Path, repo_id: str | None = None):
    """The DPA at `root` as a ``LeRobotDataset`` (offline)."""
    meta, _ = read_dpa_meta(root)
    return load_lerobot(root, repo_id or meta["repo_id"])
