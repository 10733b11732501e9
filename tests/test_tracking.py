"""MLflow tracking: an unreachable server is a clear error before any work starts; the local store works."""

import socket

import pytest

from maptca.tracking import Tracker, TrackingError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_tracking_server_fails_before_the_run_starts(tmp_path):
    uri = f"http://127.0.0.1:{_free_port()}"   # nothing listens there
    ran = []
    with pytest.raises(TrackingError, match=f"MLflow tracking server {uri} is unreachable"):
        with Tracker(tmp_path, "maptca/lh1", uri=uri).run("bc", {}, {}):
            ran.append(True)
    assert not ran


def test_local_store_run_keeps_metrics_and_is_resumed_by_id(tmp_path):
    from mlflow.tracking import MlflowClient

    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    with tracker.run("bc", {"method": "bc"}, {"epochs": 2}) as run:
        run({"losses/x": 1.0}, 1)
        first = run.run_id
    with tracker.run("bc", {"method": "bc"}, {"epochs": 2}, resume_run_id=first) as run:
        run({"losses/x": 0.5, "nan_is_dropped": float("nan")}, 2)
        assert run.run_id == first
    client = MlflowClient(tracker.uri)
    history = client.get_metric_history(first, "losses/x")
    assert [(m.step, m.value) for m in history] == [(1, 1.0), (2, 0.5)]
    r = client.get_run(first)
    assert r.data.params["epochs"] == "2" and r.data.tags["method"] == "bc" and r.info.status == "FINISHED"
    assert "nan_is_dropped" not in r.data.metrics
