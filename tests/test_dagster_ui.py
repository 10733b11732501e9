"""The graph as the Dagster UI serves it: a real `dagster dev` process on a free port, queried and driven
through its GraphQL API the way the UI does."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LOCATION, REPOSITORY = "pipelines.definitions", "__repository__"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    def __init__(self, port: int):
        self.url = f"http://127.0.0.1:{port}"

    def gql(self, query: str, variables: dict | None = None) -> dict:
        req = urllib.request.Request(f"{self.url}/graphql", json.dumps({"query": query, "variables": variables or {}}).encode(),
                                     {"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=60) as r:
            body = json.load(r)
        assert "errors" not in body, body["errors"]
        return body["data"]


@pytest.fixture(scope="module")
def dagster_dev(tmp_path_factory):
    work = tmp_path_factory.mktemp("dagster_dev")
    home = work / "home"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    port = _free_port()
    env = {**os.environ, "DAGSTER_HOME": str(home), "PYTHONPATH": str(REPO)}
    log = open(work / "dagster_dev.log", "w")
    # cwd = the temp dir: the Storage resource's relative roots (outputs/, datasets/) land there
    proc = subprocess.Popen([sys.executable, "-m", "dagster", "dev", "-m", LOCATION, "-h", "127.0.0.1", "-p", str(port)],
                            cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    server = _Server(port)
    try:
        deadline = time.time() + 180
        while True:
            try:
                with urllib.request.urlopen(f"{server.url}/server_info", timeout=5):
                    break
            except (urllib.error.URLError, OSError):
                if proc.poll() is not None or time.time() > deadline:
                    raise AssertionError(f"dagster dev did not come up:\n{(work / 'dagster_dev.log').read_text()[-3000:]}")
                time.sleep(1)
        server.work = work
        yield server
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()


def test_every_asset_is_served_with_description_partitions_checks_and_code_version(dagster_dev):
    from assets_defs import ALL_ASSETS

    nodes = dagster_dev.gql("""{ assetNodes { assetKey { path } description isPartitioned partitionKeys opVersion
        groupName assetChecksOrError { ... on AssetChecks { checks { name } } } } }""")["assetNodes"]
    served = {n["assetKey"]["path"][0]: n for n in nodes}
    assert set(served) == {k.to_user_string() for a in ALL_ASSETS for k in a.keys}
    for name, n in served.items():
        assert n["description"] and n["opVersion"] and n["groupName"], name
    assert served["dappo_checkpoint"]["partitionKeys"] == ["lh1", "lh2", "lh3", "lh4", "lh1_unseen", "lh2_unseen"]
    assert served["tca_checkpoint"]["partitionKeys"] == ["lh1", "lh2", "lh3", "lh4"]
    assert not served["table_ii"]["isPartitioned"]
    checks = {c["name"] for c in served["dappo_checkpoint"]["assetChecksOrError"]["checks"]}
    assert checks == {"dappo_checkpoint_loads"}
    repos = dagster_dev.gql("""{ repositoriesOrError { ... on RepositoryConnection { nodes { name
        jobs { name } schedules { name cronSchedule } } } } }""")["repositoriesOrError"]["nodes"]
    assert {j["name"] for j in repos[0]["jobs"]} >= {"main_job", "baselines_job", "reevaluation_job"}
    assert repos[0]["schedules"] == [{"name": "daily_reevaluation", "cronSchedule": "0 3 * * *"}]


def test_a_materialization_launched_through_graphql_succeeds(dagster_dev):
    launch = dagster_dev.gql("""mutation($p: ExecutionParams!) { launchPipelineExecution(executionParams: $p) {
        __typename ... on LaunchRunSuccess { run { runId } } ... on PythonError { message } } }""", {"p": {
        "selector": {"repositoryLocationName": LOCATION, "repositoryName": REPOSITORY, "jobName": "main_job",
                     "assetSelection": [{"path": ["scene"]}]},
        "mode": "default", "runConfigData": {},
        "executionMetadata": {"tags": [{"key": "dagster/partition", "value": "lh2"}]}}})["launchPipelineExecution"]
    assert launch["__typename"] == "LaunchRunSuccess", launch
    run_id, status = launch["run"]["runId"], None
    deadline = time.time() + 240
    while time.time() < deadline:
        status = dagster_dev.gql("query($id: ID!) { runOrError(runId: $id) { ... on Run { status } } }",
                                 {"id": run_id})["runOrError"]["status"]
        if status in ("SUCCESS", "FAILURE", "CANCELED"):
            break
        time.sleep(1)
    assert status == "SUCCESS"
    assert list((dagster_dev.work / "outputs" / "scene" / "lh2").iterdir()), "the scene was written"
    mats = dagster_dev.gql("""{ assetNodes(assetKeys: [{path: ["scene"]}]) {
        assetMaterializations(partitions: ["lh2"]) { runId partition } } }""")["assetNodes"][0]["assetMaterializations"]
    assert [m["runId"] for m in mats] == [run_id]
