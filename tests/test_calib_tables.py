"""experiments/calib_tables.py and its report (experiments/calib_report.py): the commands
it lists and the report it writes, on synthetic evaluation and probe files whose numbers
are known."""

import dataclasses
import json
import pathlib

import reflective_jax  # noqa: F401
import pytest

from experiments import calib_report as cr
from experiments import calib_tables as ct
from experiments.paper_report import run_name


def _episodes(rates: dict[str, float], n: int, offset: int = 0) -> list[dict]:
  """n episodes per category; the first round(rate * n) succeed (rollout ids offset..)."""
  out = []
  for cat, rate in rates.items():
    for r in range(n):
      out.append({"category": cat, "task_id": r % 9, "rollout": offset + r, "success": r < round(rate * n),
                  "bias_pos_mm": [22.0 + (r % 15), -21.0, 20.0] if cat.startswith("calib") else [0, 0, 0]})
  return out


def _write(path, episodes):
  path.mkdir(parents=True, exist_ok=True)
  cats = sorted({e["category"] for e in episodes})
  (path / "results.json").write_text(json.dumps(
      {"episodes": episodes, "categories": [{"name": c} for c in cats],
       "device": {"platform": "cpu", "kind": "test"}}))


def _probe(path, slopes):
  path.mkdir(parents=True, exist_ok=True)
  (path / "probe.json").write_text(json.dumps({"slopes": {
      k: {"slope": v, "stderr": 0.01, "deltas_mm": [-10, 10], "mean_response_mm": [-10 * v, 10 * v]}
      for k, v in slopes.items()}, "switch": {"chunks_to_converge": 2}}))


@pytest.fixture()
def made(tmp_path):
  args = ct.CalibArgs(out=str(tmp_path), variants=("calib_reactive_k1", "calib_oao_k4"), seeds=(0, 1, 2))
  n = 40
  for s in args.seeds:
    for v, hard in (("calib_reactive_k1", 0.1), ("calib_oao_k4", 0.8 - 0.1 * s)):
      run = tmp_path / run_name(v, s)
      _write(run / "eval" / "calib-main", _episodes({"nominal": 0.9, "calib_hard": hard}, n))
      _write(run / "eval" / "calib-extra", _episodes({"calib_extrap": hard / 2, "camera_hard": 0.8}, n))
      _probe(run / "probe", {"proprio": 0.0, "actions": 0.0, "both": 0.0} if v == cr.BASELINE else
             {"proprio": 0.95, "actions": 1.05, "both": 0.05})
      (run / "config.json").write_text(json.dumps({"data": {"batch_size": 64}}))
  for b in cr.BOUNDS:
    rate = 0.0 if b == "blind_expert" else 1.0
    _write(tmp_path / "bounds" / b / "calib-main", _episodes({"nominal": 1.0, "calib_hard": rate}, n))
    _write(tmp_path / "bounds" / b / "calib-extra", _episodes({"calib_extrap": rate, "camera_hard": 1.0}, n))
  return args


def test_report_pools_pairs_and_checks_goals(made):
  md = ct.report(made)
  # Pooled over 3 seeds: reactive 12/120 on hard; OAO' 32+28+24 = 84/120.
  assert "| calib_reactive_k1 (3 seeds) | none, K=1 | 90.0" in md
  assert "70.0 [" in md and "10.0 [" in md
  # Paired: the variant solves 72 episodes the baseline does not, never the reverse.
  assert "+60.0 (0/72, p<0.001)" in md
  assert "Bias-blind expert (floor) | privileged | 100.0" in md
  goals = "\n".join(l for l in md.splitlines() if l.startswith("- ") and ":" in l)
  assert "OAO' >= reactive + 30 points on hard Rob. Calib† over >= 3 seeds, every seed positive, paired p < 0.01: met (+60.0" in goals
  assert "per seed +70.0, +60.0, +50.0" in goals
  assert "within 10 points of its own nominal success under hard Rob. Calib†: not met" in goals
  assert "slopes in [0.7, 1.3] (proprio, actions) and |both| < 0.15: met" in goals
  assert "|slope| < 0.15 for calib_reactive_k1: met" in goals
  assert "No loss against reactive on nominal (>= -3 points): met (+0.0" in goals
  for name in ("RESULTS.md", "summary.json", "success_vs_bias.png", "probe_slopes.png"):
    assert (made.out and __import__("pathlib").Path(made.out, name).is_file())


def test_report_has_a_column_per_replay_length_and_reads_the_single_replay_format(made):
  """Seed 0 probed at J = 3 and 6, seed 1 in the format with one replay keyed ``rebias``
  (J = 3): the J = 3 column pools both seeds, J = 6 has seed 0 alone, reactive has '–'."""
  oao = {"proprio": 0.95, "actions": 1.05, "both": 0.05}
  run0, run1 = (pathlib.Path(made.out) / run_name("calib_oao_k4", s) for s in (0, 1))
  _probe(run0 / "probe", {**oao, "rebias-3": 0.1, "rebias-6": 0.3})
  _probe(run1 / "probe", {**oao, "rebias": 0.2})
  f = run1 / "probe" / "probe.json"
  old = json.loads(f.read_text())
  old["slopes"]["rebias"]["chunks"] = 3
  f.write_text(json.dumps(old))
  md = ct.report(made)
  head = next(l for l in md.splitlines() if l.startswith("| run | proprio"))
  assert head.endswith("| re-biased replay, J = 3 | re-biased replay, J = 6 | switch: chunks to re-converge |")
  row = next(l for l in md.splitlines() if l.startswith("| calib_oao_k4 | 0.95"))
  cells = [c.strip() for c in row.strip("|").split("|")]
  assert cells[-3:-1] == ["0.15 ± 0.07 (2 seeds)", "0.30 (s.e. 0.01, 1 seed)"]
  _probe(run0 / "probe", oao)                     # seed 0 without the replay, seed 1 with it
  md = ct.report(made)
  row = next(l for l in md.splitlines() if l.startswith("| calib_oao_k4 | 0.95"))
  assert [c.strip() for c in row.strip("|").split("|")][-2] == "0.20 (s.e. 0.01, 1 seed)"
  reactive = next(l for l in md.splitlines() if l.startswith("| calib_reactive_k1 | 0.00"))
  assert [c.strip() for c in reactive.strip("|").split("|")][-3:-1] == ["–", "–"]


def test_a_variant_outside_tables_3a_and_3b_gets_a_table_2_row(made):
  run = pathlib.Path(made.out) / "calib_oao_cmd_k4"
  _write(run / "eval" / "calib-main", _episodes({"nominal": 0.5, "calib_hard": 0.25}, 40))
  (run / "config.json").write_text(json.dumps({"data": {"batch_size": 64}}))
  md = ct.report(made)
  table2 = md[md.index("### Table 2"):md.index("N per cell:")]
  assert "| calib_oao_cmd_k4 (1 seed) | OAO', O' paired with its command, K=4 | 50.0" in table2
  assert table2.index("calib_oao_k4 (3 seeds)") < table2.index("calib_oao_cmd_k4")


def test_a_relative_action_variant_is_paired_with_the_reactive_one_of_its_space(made):
  for v, hard in (("calib_reactive_rel_k1", 0.2), ("calib_oao_rel_k4", 0.5)):
    run = pathlib.Path(made.out) / v
    _write(run / "eval" / "calib-main", _episodes({"nominal": 0.9, "calib_hard": hard}, 40))
    (run / "config.json").write_text(json.dumps({"data": {"batch_size": 64}}))
  md = ct.report(made)
  pairs = md[md.index("### Paired against"):]
  # 20 hard episodes against 8 on the same rollout ids: 12 only the variant solved.
  assert "| calib_oao_rel_k4 | calib_reactive_rel_k1 | +0.0 (0/0, p=1.000) | +30.0 (0/12, p<0.001) |" in pairs
  assert "\n| calib_reactive_rel_k1 |" not in pairs    # a baseline is not paired
  assert "| calib_oao_k4 | calib_reactive_k1 |" in pairs


def test_commands_and_bad_input(made):
  assert ct.generate_argv(made)[:3] == ["generate", "--out", f"{made.out}/data"]
  cmd = ct.driver_command(ct.CalibArgs(out="runs/c", seeds=(1, 2), match_real_frames=False,
                                       train_flags="--model.depth 2"))
  assert cmd == ("python -m experiments.calib_tables --out runs/c --seeds 1 2 --no-match-real-frames "
                 "--train-flags='--model.depth 2'")
  assert "--proprio-frame" in ct.generate_argv(made)
  argv = ct.eval_argv(made, "main", ct.Path("x"), "RUN")
  assert argv[argv.index("--categories") + 1:argv.index("--categories") + 3] == ["nominal", "calib_hard"]
  assert argv[argv.index("--eviction") + 1] == "exact"
  assert "--run-dir" not in ct.eval_argv(made, "extra", ct.Path("x"), policy="expert")
  assert ct.batch_size(ct.CalibArgs(match_real_frames=False), "calib_oao_k4") == 64
  with pytest.raises(ValueError, match="valid"):
    ct.check(ct.CalibArgs(variants=("calib_oao_k5",)))
  with pytest.raises(ValueError, match="distinct seeds"):
    ct.check(ct.CalibArgs(seeds=(0, 0)))
  with pytest.raises(ValueError, match="--export"):
    ct.check(ct.CalibArgs(export=("oao",)))
  with pytest.raises(FileNotFoundError, match="generate stage"):
    ct.batch_size(ct.CalibArgs(out=made.out), "calib_oao_k4")


def test_every_variant_is_a_registered_experiment_of_its_context_and_k():
  """Each variant the driver accepts trains as ``reflective-jax train NAME`` (a module in
  ``experiments.EXPERIMENTS``) with the K the report files it under; every experiment
  module on disk is registered."""
  import experiments  # pylint: disable=import-outside-toplevel
  on_disk = {p.stem for p in pathlib.Path(experiments.__file__).parent.glob("*.py")
             if "def get_config" in p.read_text()}
  assert on_disk == set(experiments.EXPERIMENTS)
  for name, (_, k) in cr.VARIANTS.items():
    cfg = experiments.get_experiment(name)()
    assert cfg.name == name and cfg.model.context_frames == k, name


def test_probe_every_keeps_the_checkpoints_probes_each_and_reports_the_slopes_over_training(made):
  args = dataclasses.replace(made, probe_every=1000, train_flags="--ckpt-every 500")
  argv = ct._train_argv(args, "calib_oao_k4", 64, 0)
  from reflective_jax.train import loop
  cfg = loop.parse(argv[1:])
  assert (cfg.ckpt_every, cfg.keep) == (1000, cfg.steps // 1000 + 2)   # overrides the train flags
  run = pathlib.Path(made.out) / "calib_oao_k4"
  assert ct.earlier_steps(args, run) == [] and ct._evaluated(args, "calib_oao_k4", 0)
  for step in (1000, 2000, 3000):
    (run / "checkpoints" / str(step)).mkdir(parents=True)
  assert ct.earlier_steps(args, run) == [1000, 2000] and ct.earlier_steps(made, run) == []
  assert not ct._evaluated(args, "calib_oao_k4", 0)       # the earlier probes are still to run
  argv = ct.probe_argv(args, run, 2000)
  assert argv[argv.index("--step") + 1] == "2000"
  assert argv[argv.index("--out") + 1] == str(cr.probe_step_dir(run, 2000))
  assert "--step" not in ct.probe_argv(args, run)
  for step, gain in ((1000, 0.1), (2000, 0.4)):
    _probe(cr.probe_step_dir(run, step), {"proprio": gain, "actions": 1.0, "both": gain - 1.0})
  assert ct._evaluated(args, "calib_oao_k4", 0)
  final = json.loads((run / "probe" / "probe.json").read_text())
  (run / "probe" / "probe.json").write_text(json.dumps({**final, "policy": {"checkpoint_step": 3000}}))
  assert [s for s, _ in cr.probes_over_training(args, "calib_oao_k4", 0)] == [1000, 2000, 3000]
  assert cr.probes_over_training(args, "calib_oao_k4", 1) == []       # no earlier probes
  text = ct.report(args)
  assert "### The probe over training" in text
  assert "| calib_oao_k4 | 2000 | 0.40 | 1.00 | -0.60 | – | – |" in text
  assert "| calib_oao_k4 | 3000 | 0.95 | 1.05 | 0.05 | – | – |" in text
  assert "--step 1000" in text                              # the earlier probes' commands
  summary = json.loads((pathlib.Path(made.out) / "summary.json").read_text())
  assert summary["slopes_over_training"]["calib_oao_k4"][0] == [1000, {"proprio": 0.1, "actions": 1.0,
                                                                       "both": -0.9}]
  with pytest.raises(ValueError, match="--probe-every"):
    ct.check(ct.CalibArgs(probe_every=-1))


def test_success_against_bias_pools_every_seed_on_the_shared_instances():
  # Two seeds on the same (category, task, rollout) keys: seed 0 solves none, seed 1 all,
  # so the pooled rate is 50% in every bin; non-calibration episodes are left out.
  seed0 = {("calib_hard", 0, r): {"bias_pos_mm": [21.0 + 5 * (r % 2), 0, 0], "success": False}
           for r in range(4)}
  seed1 = {k: {**e, "success": True} for k, e in seed0.items()}
  nominal = {("nominal", 0, 0): {"bias_pos_mm": [0, 0, 0], "success": True}}
  assert cr.bias_bins([{**seed0, **nominal}, seed1]) == [(22.5, 50.0), (27.5, 50.0)]
  assert cr.bias_bins([seed1]) == [(22.5, 100.0), (27.5, 100.0)]


def test_a_finished_run_without_its_checkpoint_is_not_trained_again(made, monkeypatch):
  """A report folder's run (evaluations and probe, no checkpoint) that a flag asks more of
  (here the fast-eviction check) is refused before any job starts, not retrained."""
  started = []
  monkeypatch.setattr(ct.workers, "run_pool", lambda *a, **k: started.append(a))
  ct.train_all(made)                                   # every run finished: nothing to do
  assert started and started[-1][1] == []
  check = dataclasses.replace(made, eviction_check=True)
  assert ct.unfinishable(check, [("calib_oao_k4", "calib_oao_k4", 0)]) == ["calib_oao_k4"]
  with pytest.raises(ValueError, match=r"calib_oao_k4'\] hold probes or evaluations but no checkpoint"):
    ct.train_all(check)
  assert len(started) == 1
  fresh = dataclasses.replace(made, seeds=(3,))         # nothing made yet: trained as usual
  assert ct.unfinishable(fresh, [("calib_oao_k4-seed3", "calib_oao_k4", 3)]) == []
