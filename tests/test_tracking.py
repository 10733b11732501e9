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


def test_a_run_is_tagged_with_the_machine_it_ran_on(tmp_path):
    """A seed fixes a training on one kind of CPU only, so every run says which CPU and kernels it had."""
    import torch
    from mlflow.tracking import MlflowClient

    from maptca.host import cpu_model

    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    with tracker.run("bc", {"method": "bc"}, {}) as run:
        run_id = run.run_id
    tags = MlflowClient(tracker.uri).get_run(run_id).data.tags
    assert tags["host/torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert tags["host/torch"] == torch.__version__ and tags["host/cpu"] == cpu_model() != ""
    assert tags["method"] == "bc"


def test_the_cpu_model_is_read_from_cpuinfo(tmp_path):
    from maptca.host import cpu_model

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Test CPU @ 2.60GHz\n")
    assert cpu_model(str(info)) == "Test CPU @ 2.60GHz"
    assert cpu_model(str(tmp_path / "missing")) != ""   # no cpuinfo: platform's answer
