"""The issue-8 experiment driver (experiments/paper_tables.py) without running it: every
variant's commands parse to matched-budget configs, and the report computes its tables
and goal checks from the evaluation files (synthetic here, with known counts)."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import paper_tables as pt
from reflective_jax.eval import report
from reflective_jax.train import loop


def test_variants_share_one_budget():
  args = pt.PaperArgs(out="/tmp/p", frames_per_batch=64, train_flags="--steps 12 --optim.lr 3e-4")
  cfgs = {v: loop.parse(pt.train_argv(args, v)[1:]) for v in pt.VARIANTS}
  for v, c in cfgs.items():
    assert (c.model.context, c.model.context_frames) == pt.VARIANTS[v]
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
  assert all(not loop.parse(pt.train_argv(no_proprio, v)[1:]).model.use_proprio for v in pt.VARIANTS)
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
  for v, (_, k) in pt.VARIANTS.items():
    cfg = loop.parse(pt.train_argv(args, v)[1:])
    valid = sampler.mean_valid_frames(lengths, k, cfg.model.chunk, 5)
    assert cfg.data.batch_size == round(60 / valid), v
    assert (cfg.data.batch_size > 60 // k) == (k > 1), v   # padding makes K>1 batches larger


def _write_eval(run_dir, suite, counts, n):
  cats = [{"name": name, "label": name, **report._rate(k, n)} for name, k in counts.items()]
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
  _write_eval(tmp_path / "reflective_k8", pt.BLIND, {"camera_dagger": 60, "robot_calib_dagger": 75}, n)
  md = pt.report(args)
  lo, hi = report.wilson(150, n)
  # --blind-eval: plus-hard with and without context side by side, only for variants that have it.
  blind = md.split("### Does the model read its context?")[1].split("###")[0]
  lo_b, hi_b = report.wilson(75, n)
  assert f"| reflective_k8 | OAO' | 8 | 46.7" in blind and f"25.0 [{100 * lo_b:.1f}, {100 * hi_b:.1f}]" in blind
  assert "ablation_O" not in blind
  assert pt.eval_names(dataclasses.replace(args, blind_eval=True), "reactive_k1") == ("nominal", "plus-hard")
  argv = pt.eval_argv(args, "reflective_k8", pt.BLIND)
  import tyro
  from reflective_jax.eval import run as eval_run
  e = tyro.cli(eval_run.EvalArgs, args=argv[1:])
  assert (e.suite, e.blind_context) == ("plus-hard", True)
  assert e.out == str(tmp_path / "reflective_k8" / "eval" / pt.BLIND)
  assert f"50.0 [{100 * lo:.1f}, {100 * hi:.1f}]" in md      # reflective_k8, Rob. Calib†
  goals = pt.goal_checks({v: pt._load(args, v) for v in successes})
  assert goals[0].startswith("- Reflective K=8 ≥ 10 points") and ": met (+20.0 points" in goals[0]
  assert ": not met (-3.3 points)" in goals[1]                # 230 vs 240 of 300 nominally
  assert ": met (O 38.3, OA 39.2, OAO' 48.3)" in goals[2]
  assert (tmp_path / "curves.png").stat().st_size > 0
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["trained"]["reactive_k1"]["steps"] == 30
  assert "Matched budget: every variant trained 30 steps." in md
  # A missing variant is reported as not measured, not as a number.
  assert pt.goal_checks({})[0] == "- Rob. Calib† gap: not measured."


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
