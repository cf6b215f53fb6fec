"""The experiment drivers' worker pool: every job runs in its own process with its own
log, a failure is reported after the rest ran, light jobs take no slot, a job that fails
beside others runs again alone with the whole memory share."""

import json
import sys

import pytest

from experiments import workers

FAKE = '''
import json, os, pathlib, sys
from experiments import workers
spec, variant, seed = workers.worker_args(sys.argv[1:])
pathlib.Path(spec["out"], f"{variant}-{seed}").write_text(json.dumps(spec))
share = float(os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"])
print("ran", variant, seed, "share", share)
sys.exit(3 if variant == "bad" or (variant == "needs_memory" and share < 0.5) else 0)
'''


@pytest.mark.slow
def test_pool_runs_every_job_and_reports_failures(tmp_path, monkeypatch):
  (tmp_path / "fakejob.py").write_text(FAKE)
  monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{':'.join(sys.path)}")
  jobs = [("light", "light", 0), ("a", "ok", 0), ("b", "bad", 1), ("c", "ok", 2)]
  with pytest.raises(RuntimeError, match=r"\['b'\] failed"):
    workers.run_pool("fakejob", jobs, {"out": str(tmp_path), "seeds": [0, 1]}, 1, tmp_path / "logs",
                     light=frozenset({"light"}))
  for variant, seed in (("light", 0), ("ok", 0), ("bad", 1), ("ok", 2)):
    assert json.loads((tmp_path / f"{variant}-{seed}").read_text())["seeds"] == [0, 1]
  assert "ran bad 1" in (tmp_path / "logs" / "b.log").read_text()


@pytest.mark.slow
def test_pool_runs_a_failed_job_again_alone(tmp_path, monkeypatch):
  (tmp_path / "fakejob.py").write_text(FAKE)
  monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{':'.join(sys.path)}")
  jobs = [("m", "needs_memory", 0), ("a", "ok", 0), ("b", "bad", 1)]
  with pytest.raises(RuntimeError, match=r"\['b'\] failed"):
    workers.run_pool("fakejob", jobs, {"out": str(tmp_path)}, 3, tmp_path / "logs")
  log = (tmp_path / "logs" / "m.log").read_text()
  assert "ran needs_memory 0 share 0.3" in log and "ran needs_memory 0 share 0.9" in log
  assert (tmp_path / "logs" / "a.log").read_text().count("ran ok") == 1
  assert (tmp_path / "logs" / "b.log").read_text().count("ran bad") == 2


def test_worker_args():
  assert workers.worker_args(["--out", "x"]) is None
  spec, variant, seed = workers.worker_args(["--one", "k4", "--seed", "2", "--spec", json.dumps({"seeds": [0, 2]})])
  assert (spec, variant, seed) == ({"seeds": (0, 2)}, "k4", 2)
