"""The experiment driver (experiments/paper_tables.py) and its report
(experiments/paper_report.py) without running them: every variant's commands parse to
matched-budget configs, and the report computes its tables and goal checks from the
evaluation files (synthetic here, with known counts)."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import paper_report as pr
from experiments import paper_tables as pt
from reflective_jax.eval import report
from reflective_jax.train import loop


def test_variants_share_one_budget():
  args = pt.PaperArgs(out="/tmp/p", frames_per_batch=64, train_flags="--steps 12 --optim.lr 3e-4")
  cfgs = {v: loop.parse(pt.train_argv(args, v)[1:]) for v in pr.VARIANTS}
  for v, c in cfgs.items():
    assert (c.model.context, c.model.context_frames) == pr.VARIANTS[v]
    assert c.data.batch_size * c.model.context_frames == 64
    assert c.run_dir == f"/tmp/p/{v}" and c.data.path == "/tmp/p/data"
  # Apart from context, K and batch size the configs are identical.
  norm = {dataclasses.replace(c, name="", run_dir="",
                              model=c.model.replace(context="OAO'", context_frames=8),
                              data=c.data.replace(batch_size=0)) for c in cfgs.values()}
  assert len(norm) == 1 and next(iter(norm)).steps == 12 and next(iter(norm)).optim.lr == 3e-4
  import tyro
  from reflective_jax.eval import run as eval_run
  e = tyro.cli(eval_run.EvalArgs, args=pt.eval_argv(args, "k4", "plus-hard")[1:])
  assert (e.run_dir, e.suite, e.episodes_per_task) == ("/tmp/p/k4", "plus-hard", 25)
  no_proprio = dataclasses.replace(args, extra_train_flags="--model.no-use-proprio")
  assert all(not loop.parse(pt.train_argv(no_proprio, v)[1:]).model.use_proprio for v in pr.VARIANTS)
  assert all(c.model.use_proprio for c in cfgs.values())
  with pytest.raises(ValueError, match="unknown variants \\['k3'\\]"):
    pt._check(dataclasses.replace(args, variants=("k3",)))
  with pytest.raises(ValueError, match="not divisible by K=8"):
    pt._check(dataclasses.replace(args, frames_per_batch=12))


def test_match_real_frames_sizes_batches_by_valid_frames(monkeypatch, tmp_path):
  from reflective_jax.data import sampler
  args = pt.PaperArgs(out=str(tmp_path), frames_per_batch=60, match_real_frames=True,
                      train_flags="--steps 12 --data.max-gap 5")
  pt._check(args)                                   # 60 is no multiple of 8: fine here
  with pytest.raises(FileNotFoundError, match="run the generate stage first"):
    pt.batch_size(args, "k4")
  lengths = np.array([60, 61, 59, 75])
  monkeypatch.setattr(pt, "_episode_lengths", lambda a: lengths)
  for v, (_, k) in pr.VARIANTS.items():
    cfg = loop.parse(pt.train_argv(args, v)[1:])
    valid = sampler.mean_valid_frames(lengths, k, cfg.model.chunk, 5)
    assert cfg.data.batch_size == round(60 / valid), v
    assert (cfg.data.batch_size > 60 // k) == (k > 1), v   # padding makes K>1 batches larger


def _write_eval(run_dir, suite, counts, n):
  cats = [{"name": name, "label": name, **report.rate_summary(k, n)} for name, k in counts.items()]
  path = run_dir / "eval" / suite
  path.mkdir(parents=True)
  (path / "results.json").write_text(json.dumps({"suite": suite, "categories": cats}))


def test_report_tables_and_goals(tmp_path):
  n = 300
  successes = {  # variant -> (camera_dagger, robot_calib_dagger, nominal)
      "reactive_k1": (120, 90, 240), "ablation_O": (130, 100, 240),
      "ablation_OA": (125, 110, 238), "reflective_k8": (140, 150, 230)}
  args = pt.PaperArgs(out=str(tmp_path), variants=tuple(successes))
  for v, (cam, calib, nom) in successes.items():
    run_dir = tmp_path / v
    _write_eval(run_dir, "plus-hard", {"camera_dagger": cam, "robot_calib_dagger": calib}, n)
    _write_eval(run_dir, "nominal", {"nominal": nom}, n)
    (run_dir / "metrics.jsonl").write_text("\n".join(
        json.dumps({"step": s, "loss": 4.0 / s, "valid_frames": 2.0}) for s in (10, 20, 30)))
  _write_eval(tmp_path / "reflective_k8", pr.BLIND, {"camera_dagger": 60, "robot_calib_dagger": 75}, n)
  md = pt.report(args)
  lo, hi = report.wilson(150, n)
  # --blind-eval: plus-hard with and without context side by side, only for variants that have it.
  blind = md.split("### Does the model read its context?")[1].split("###")[0]
  lo_b, hi_b = report.wilson(75, n)
  assert f"| reflective_k8 | OAO' | 8 | 46.7" in blind and f"25.0 [{100 * lo_b:.1f}, {100 * hi_b:.1f}]" in blind
  assert "ablation_O" not in blind
  assert pt.eval_names(dataclasses.replace(args, blind_eval=True), "reactive_k1") == ("nominal", "plus-hard")
  argv = pt.eval_argv(args, "reflective_k8", pr.BLIND)
  import tyro
  from reflective_jax.eval import run as eval_run
  e = tyro.cli(eval_run.EvalArgs, args=argv[1:])
  assert (e.suite, e.blind_context) == ("plus-hard", True)
  assert e.out == str(tmp_path / "reflective_k8" / "eval" / pr.BLIND)
  assert f"50.0 [{100 * lo:.1f}, {100 * hi:.1f}]" in md      # reflective_k8, Rob. Calib†
  goals = pr.goal_checks({v: pr._load(args, v) for v in successes})
  assert goals[0].startswith("- Reflective K=8 ≥ 10 points") and ": met (+20.0 points" in goals[0]
  assert ": not met (-3.3 points)" in goals[1]                # 230 vs 240 of 300 nominally
  assert ": met (O 38.3, OA 39.2, OAO' 48.3)" in goals[2]
  assert (tmp_path / "curves.png").stat().st_size > 0
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["trained"]["reactive_k1"]["steps"] == 30
  assert "Matched budget: every variant trained 30 steps." in md
  # A missing variant is reported as not measured, not as a number.
  assert pr.goal_checks({})[0] == "- Rob. Calib† gap: not measured."


def test_report_describes_runs_with_their_stored_arguments(tmp_path):
  made = pt.PaperArgs(out=str(tmp_path), variants=("k2",), train_flags="--steps 7", eval_episodes_per_task=3)
  pt._save_args(made)
  _write_eval(tmp_path / "k2", "nominal", {"nominal": 5}, 12)
  # Reported later with defaults on the command line: the stored arguments describe the run.
  md = pt.report(pt.PaperArgs(out=str(tmp_path), variants=("k2",)))
  assert "flags `--steps 7`" in md and "N = 12 episodes per cell" in md
  assert "differs in ['eval_episodes_per_task', 'train_flags']" in md
  # Another call may add variants with the same arguments, but not mix in other ones.
  pt._save_args(dataclasses.replace(made, variants=("k4",), parallel=1))
  with pytest.raises(ValueError, match=r"other values of \['train_flags'\]"):
    pt._save_args(dataclasses.replace(made, train_flags="--steps 8"))


def _write_episodes(run_dir, suite, solved, n):
  """An evaluation file whose episodes are listed: category -> set of solved rollout ids of n."""
  cats = [{"name": c, "label": c, **report.rate_summary(len(ids), n)} for c, ids in solved.items()]
  eps = [{"category": c, "task_id": 0, "rollout": i, "success": i in ids}
         for c, ids in solved.items() for i in range(n)]
  path = run_dir / "eval" / suite
  path.mkdir(parents=True)
  (path / "results.json").write_text(json.dumps(
      {"suite": suite, "categories": cats, "episodes": eps,
       "device": {"platform": "gpu", "kind": "NVIDIA H200", "count": 1}}))


def test_seeds_pool_per_cell_and_pair_with_the_baseline(tmp_path):
  n = 20
  args = pt.PaperArgs(out=str(tmp_path), variants=("reactive_k1", "k4"), seeds=(0, 1),
                      train_flags="--steps 12")
  cfg = loop.parse(pt.train_argv(args, "k4", batch=4, seed=1)[1:])
  assert (cfg.run_dir, cfg.seed) == (str(tmp_path / "k4-seed1"), 1)
  assert loop.parse(pt.train_argv(args, "k4", batch=4)[1:]).run_dir == str(tmp_path / "k4")
  assert pt.eval_argv(args, "k4", "nominal", 1)[2] == str(tmp_path / "k4-seed1")
  # Rob. Calib† solved rollout ids per (variant, seed); nominal: the same for everyone.
  calib = {("reactive_k1", 0): set(range(10)), ("reactive_k1", 1): set(range(8)),
           ("k4", 0): set(range(4, 16)), ("k4", 1): set(range(14))}
  for (v, s), ids in calib.items():
    run_dir = tmp_path / pr.run_name(v, s)
    _write_episodes(run_dir, "plus-hard", {"camera_dagger": set(range(5)), "robot_calib_dagger": ids}, n)
    _write_episodes(run_dir, "nominal", {"nominal": set(range(15))}, n)
  pooled = pr._load(args, "k4")["robot_calib_dagger"]
  assert (pooled["successes"], pooled["n"], pooled["seeds"]) == (26, 40, 2)
  assert pooled["ci95"] == list(report.wilson(26, 40))
  md = pt.report(args)
  assert "runs trained and evaluated on: gpu (NVIDIA H200)" in md
  lo, hi = report.wilson(26, 40)
  assert f"| k4 | OAO' | 4 | 25.0 " in md and f"65.0 [{100 * lo:.1f}, {100 * hi:.1f}]" in md
  # Paired by (seed, rollout): seed 0 has 4 baseline-only and 6 k4-only, seed 1 0 and 6.
  p = report.mcnemar_exact(4, 12)
  assert f"| k4 | +0.0 (0/0, p=1.000) | +20.0 (4/12, p={p:.3f}) | +0.0 (0/0, p=1.000) |" in md
  # Per seed: 60.0 and 70.0 for k4, mean 65.0, sample standard deviation 7.1.
  seeds = md.split("### Per seed")[1].split("###")[0]
  assert "| k4 | 1 | 25.0 | 70.0 | 75.0 |" in seeds and "| **k4** | mean ± sd | 25.0 ± 0.0 | 65.0 ± 7.1 |" in seeds
  assert "k4-seed1 --seed 1" not in md and "--run-dir " + str(tmp_path / "k4-seed1") in md
  assert "did not all train on the same data" not in md
  for v, s in calib:                               # one seed's dataset was regenerated elsewhere
    (tmp_path / pr.run_name(v, s) / "norm_stats.json").write_text("{\"mean\": %d}" % (s == 1))
  assert pr.data_groups(args) == [["reactive_k1", "k4"], ["reactive_k1-seed1", "k4-seed1"]]
  assert "did not all train on the same data" in pt.report(args)
  with pytest.raises(ValueError, match="distinct seeds"):
    pt._check(dataclasses.replace(args, seeds=(1, 1)))
  # Arguments stored before --seeds (one `seed`) are read as seed 0, and refused otherwise.
  pt._save_args(args)
  stored = json.loads((tmp_path / pr.ARGS_FILE).read_text())
  assert "seeds" not in stored
  (tmp_path / pr.ARGS_FILE).write_text(json.dumps({**stored, "seed": 0}))
  assert pr.made_with(args)[1] == []
  (tmp_path / pr.ARGS_FILE).write_text(json.dumps({**stored, "seed": 3}))
  with pytest.raises(ValueError, match="seed 3"):
    pr.made_with(args)


def test_worker_processes_get_their_variant_and_seed(monkeypatch):
  called = []
  monkeypatch.setattr(pt, "train_and_eval_one", lambda a, name, seed: called.append((a.seeds, name, seed)))
  spec = json.dumps(dataclasses.asdict(pt.PaperArgs(out="/tmp/p", seeds=(0, 2))))
  pt.main(["--one", "k4", "--seed", "2", "--spec", spec])      # as train_all starts them
  assert called == [((0, 2), "k4", 2)]


def test_goal_thresholds_are_inclusive():
  def cell(k, n=300):
    return {"robot_calib_dagger": report.rate_summary(k, n), "nominal": report.rate_summary(k, n)}
  # 246 vs 252 of 300 is exactly -2.0 points (in floating point, -2.0000000000000018).
  goals = pr.goal_checks({"reactive_k1": cell(252), "reflective_k8": cell(246)})
  assert ": met (-2.0 points)" in goals[1]
  assert ": not met (-2.3 points)" in pr.goal_checks({"reactive_k1": cell(253), "reflective_k8": cell(246)})[1]


def test_goals_pool_only_the_seeds_both_variants_have(tmp_path):
  n = 20
  args = pt.PaperArgs(out=str(tmp_path), variants=("reactive_k1", "reflective_k8"), seeds=(0, 1),
                      train_flags="--steps 12")
  # reactive_k1 has seeds 0 and 1, reflective_k8 only seed 0; seed 1 of the baseline is far
  # worse, so pooling it in would flatter reflective_k8 by 10 points.
  calib = {("reactive_k1", 0): 10, ("reactive_k1", 1): 6, ("reflective_k8", 0): 12}
  for (v, s), k in calib.items():
    run_dir = tmp_path / pr.run_name(v, s)
    _write_episodes(run_dir, "plus-hard", {"camera_dagger": set(range(5)),
                                           "robot_calib_dagger": set(range(k))}, n)
    _write_episodes(run_dir, "nominal", {"nominal": set(range(k))}, n)
  assert pr.common_seeds(args, ("reactive_k1", "reflective_k8")) == (0,)
  md = pt.report(args)
  goals = md.split("### Goals")[1].split("###")[0]
  assert "not met (+10.0 points" in goals and "met (+10.0 points)" in goals
  assert "reactive_k1 / reflective_k8 goals pool seeds 0 only" in goals
  # The table still pools every seed a variant has: (10 + 6) / 40.
  assert "| reactive_k1 | none | 1 | 25.0 " in md and "40.0 [" in md
  assert "# reflective_k8-seed1: not run" in md
