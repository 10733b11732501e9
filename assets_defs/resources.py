"""Resources: where assets write their artifacts."""

from __future__ import annotations

from pathlib import Path

from dagster import ConfigurableResource

from maptca.io_utils import atomic_dir


class Storage(ConfigurableResource):
    """The output root for heavy artifacts (compiled scenes, datasets, checkpoints, reports).

    Attributes:
        root: folder for all artifacts; relative paths are taken from the working directory.
        datasets_root: folder for LeRobot datasets (``datasets/`` of the project by default).
        mlflow_uri: MLflow tracking URI (e.g. ``http://mlflow:5000``); empty: a local sqlite store.
    """

    root: str = "outputs"
    datasets_root: str = "datasets"
    mlflow_uri: str = ""

    def tracker(self, partition: str):
        """The MLflow tracker for one LH task partition (experiment ``maptca/<partition>``); `mlflow_uri` empty:
        the local sqlite store under ``root/mlflow``."""
        from maptca.tracking import Tracker

        return Tracker(root=self.path("mlflow"), experiment=f"maptca/{partition}", uri=self.mlflow_uri)

    def dataset_path(self, repo_id: str) -> Path:
        """Where the LeRobot dataset `repo_id` lives: ``datasets_root/repo_id`` (lerobot's own layout)."""
        return Path(self.datasets_root).resolve() / repo_id

    def path(self, *parts: str) -> Path:
        """The absolute path of ``root/parts...`` (not created)."""
        return Path(self.root).resolve().joinpath(*parts)

    def atomic_dir(self, *parts: str):
        """`maptca.io_utils.atomic_dir` on ``root/parts...``: the folder is replaced whole or not at all."""
        return atomic_dir(self.path(*parts))
