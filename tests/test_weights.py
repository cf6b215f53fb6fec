"""import-weights against an independent implementation: tests/fixtures/paligemma_tiny.npz
holds a tiny random PaliGemma built in Hugging Face transformers (tools/reference_fixture.py),
its weights in big_vision's and openpi's layouts, and its outputs. Imported into a
``base``-architecture model of the same (tiny) size, this project's forward must match
them to 1e-4 in float32."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reflective_jax import cli
from reflective_jax.data.pipeline import DataConfig
from reflective_jax.model import policy, transformer, vision
from reflective_jax.model.configs import get_config
from reflective_jax.model.masks import Role
from reflective_jax.train import loop, optim
from reflective_jax.train.config import TrainConfig
from reflective_jax.weights import convert, mapping, sources

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "paligemma_tiny.npz")
DATA = dict(np.load(FIXTURE))
DIMS = {k[len("config/"):]: int(v) for k, v in DATA.items() if k.startswith("config/")}
SIZE = ["image_size", "patch_size", "vit_width", "vit_depth", "vit_heads", "vit_mlp_dim", "width",
        "depth", "num_heads", "num_kv_heads", "head_dim", "mlp_dim", "vocab_size", "expert_width",
        "expert_mlp_dim"]
SETS = [f"{k}={DIMS[k]}" for k in SIZE] + ["dtype=float32", "remat=false", "max_lang_tokens=8",
                                           "context_frames=2"]
CFG = get_config("base", **{k: DIMS[k] for k in SIZE}, dtype="float32", remat=False,
                 max_lang_tokens=8, context_frames=2)


def _flat(kind):
  return {k[len(kind) + 1:]: v for k, v in DATA.items() if k.startswith(kind + "/")}


def _write_source(kind, tmp_path, flat=None, name="pt_tiny"):
  flat = _flat(kind) if flat is None else flat
  if kind == mapping.PALIGEMMA:
    path = str(tmp_path / f"{name}.npz")
    np.savez(path, **{f"params/{k}": v for k, v in flat.items()})   # 'params/' as some exports
  else:
    path = str(tmp_path / "pi05_tiny")
    sources.write_openpi(os.path.join(path, "params"), flat)
  return path


def _import_cli(kind, src, out, *extra):
  cli.main(["import-weights", "--from", kind, src, "--out", out, *[a for s in SETS for a in ("--set", s)],
            *extra])


def _fresh_then_imported(out):
  return convert.load_into(out, policy.init(CFG, jax.random.key(0)), CFG)


def _close(got, ref):
  np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())


@jax.jit
def _vlm_forward(params, images, ids):
  img = vision.encode_images(CFG, params["vit"], images[None])[0]
  # PaliGemma's prefix: [image tokens | text tokens], full attention, positions 0..L-1.
  lang = params["lang_embed"][ids] * np.sqrt(CFG.width)
  xp = jnp.concatenate([img, lang])[None]
  n, t = xp.shape[1], lang.shape[0]
  full = transformer.Tokens(jnp.zeros((1, n), jnp.int32), jnp.full((1, n), int(Role.OBS)),
                            jnp.arange(n)[None])
  hidden, _, _ = transformer.decode(CFG, params["decoder"], xp, None, None, full)
  # Causal text: one frame per token.
  causal = transformer.Tokens(jnp.arange(t)[None], jnp.full((1, t), int(Role.OBS)), jnp.arange(t)[None])
  causal_hidden, _, _ = transformer.decode(CFG.replace(context_frames=t), params["decoder"],
                                           lang[None], None, None, causal)
  return img, hidden[0], hidden[0] @ params["lang_embed"].T, causal_hidden[0]


@pytest.mark.parametrize("kind", mapping.KINDS)
def test_imported_vlm_matches_transformers(kind, tmp_path, capsys):
  out = str(tmp_path / "imported")
  _import_cli(kind, _write_source(kind, tmp_path), out)
  assert "0 source tensors unused" in capsys.readouterr().out
  params = _fresh_then_imported(out)
  img, hidden, logits, causal_hidden = _vlm_forward(params, DATA["inputs/images"], DATA["inputs/ids"])
  _close(img, DATA["ref/vision"])
  _close(hidden, DATA["ref/prefix_hidden"])
  _close(logits, DATA["ref/logits"])
  _close(causal_hidden, DATA["ref/causal_hidden"])
  info = convert.read_report(out)
  fresh = {f["dst"]: f["init"] for f in info["fresh"]}
  assert fresh["vit/camera"] == "zeros" and fresh["special"] == "init"
  assert fresh["query_pos"] == ("zeros" if kind == mapping.OPENPI else "init")
  assert ("decoder/layers/expert/q" in fresh) == (kind == mapping.PALIGEMMA)
  assert info["counts"]["mapped"] + info["counts"]["fresh"] == len(convert.destination_shapes(CFG))
  # The freeze / 0.1x LR groups: every imported VLM tensor is in the 'vlm' group.
  labels = {convert._path(p): l for p, l in jax.tree_util.tree_flatten_with_path(
      optim.param_labels(params))[0]}
  for m in info["mapped"]:
    assert labels[m["dst"]] == ("vlm" if m["srcs"][0].removeprefix("PaliGemma/").startswith(
        ("img/", "llm/embedder", "llm/final_norm/", "llm/layers/pre_attention_norm/",
         "llm/layers/pre_ffw_norm/")) or "_1" not in m["srcs"][0] and "llm/layers" in m["srcs"][0]
        else "expert"), m


def _openpi_sincos(t, dim):   # openpi's posemb_sincos, from its equations
  frac = np.linspace(0.0, 1.0, dim // 2)
  period = 4e-3 * (4.0 / 4e-3) ** frac
  x = t[:, None] * (2 * np.pi / period)
  return np.concatenate([np.sin(x), np.cos(x)], -1)


def test_openpi_expert_computes_openpis_equations():
  """pi0.5's adaRMSNorm (x + gate * f, gate from Dense with bias), its final norm, the
  time MLP and the (32-dim, zero-padded) action projections, imported."""
  flat = _flat(mapping.OPENPI)
  arrays, report = convert.convert(mapping.OPENPI, flat, CFG)
  assert report.variant == "pi05" and not report.unused
  rng = np.random.default_rng(0)
  w = CFG.expert_width
  x, cond = rng.standard_normal((1, 3, w)), rng.standard_normal((1, 3, w))
  kern = flat["PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/kernel"][1]
  bias = flat["PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/bias"][1]
  mod = cond @ kern + bias
  scale, shift, gate = np.split(mod, 3, -1)
  normed = x / np.sqrt(np.mean(x * x, -1, keepdims=True) + 1e-6)
  y, our_gate = transformer.ada_rms_norm(jnp.asarray(x, jnp.float32), jnp.asarray(cond, jnp.float32),
                                         arrays["decoder/layers/expert/ada_mlp"][1],
                                         arrays["decoder/layers/expert/ada_mlp_b"][1])
  _close(y, normed * (1 + scale) + shift)
  _close(our_gate, gate)                         # ours: x + our_gate * f(x)
  # Time conditioning and action projections.
  params = jax.tree_util.tree_map_with_path(
      lambda p, l: jnp.asarray(arrays.get(convert._path(p), l)), policy.init(CFG, jax.random.key(1)))
  t = np.array([0.3], np.float32)
  actions = rng.standard_normal((1, CFG.chunk, CFG.action_dim)).astype(np.float32)
  xq, c = policy.query_stream(CFG, params, jnp.asarray(actions), jnp.asarray(t))
  swish = lambda v: v / (1 + np.exp(-v))
  h = swish(_openpi_sincos(t, w) @ flat["time_mlp_in/kernel"] + flat["time_mlp_in/bias"])
  _close(c[:, 0], swish(h @ flat["time_mlp_out/kernel"] + flat["time_mlp_out/bias"]))
  padded = np.zeros((1, CFG.chunk, flat["action_in_proj/kernel"].shape[0]), np.float32)
  padded[..., :CFG.action_dim] = actions
  _close(xq, padded @ flat["action_in_proj/kernel"] + flat["action_in_proj/bias"])   # query_pos = 0
  v = policy.velocity_head(params, xq)
  _close(v, (np.asarray(xq) @ flat["action_out_proj/kernel"] + flat["action_out_proj/bias"])[..., :CFG.action_dim])


def test_pi0_checkpoint_maps_plain_norms_and_reports_unused():
  flat = {k: v for k, v in _flat(mapping.OPENPI).items() if "norm_1/Dense_0" not in k and "time_mlp" not in k}
  w, L = CFG.expert_width, CFG.depth
  rng = np.random.default_rng(2)
  for norm in ("pre_attention_norm_1", "pre_ffw_norm_1"):
    flat[f"PaliGemma/llm/layers/{norm}/scale"] = rng.standard_normal((L, w)).astype(np.float32)
  flat["PaliGemma/llm/final_norm_1/scale"] = rng.standard_normal((w,)).astype(np.float32)
  flat.update({k: np.zeros(s, np.float32) for k, s in mapping.expected_source(
      mapping.OPENPI, CFG, "pi0").items() if k in mapping.PI0_ONLY})
  arrays, report = convert.convert(mapping.OPENPI, flat, CFG)
  assert report.variant == "pi0"
  assert sorted(u["src"] for u in report.unused) == sorted(mapping.PI0_ONLY)
  b = arrays["decoder/layers/expert/ada_attn_b"]
  np.testing.assert_array_equal(b[:, 0], flat["PaliGemma/llm/layers/pre_attention_norm_1/scale"])
  assert not b[:, 1:].any()                      # no shift, gate 1 (= 1 + 0)
  fresh = {f["dst"] for f in report.fresh}
  assert {"decoder/layers/expert/ada_attn", "flow_time/w1"} <= fresh


def test_nnx_value_suffix_is_dropped(tmp_path):
  flat = {"PaliGemma/llm/final_norm/scale": np.ones(3, np.float32), "action_in_proj/bias": np.zeros(2)}
  sources.write_openpi(str(tmp_path / "params"), {f"{k}/value": v for k, v in flat.items()})
  assert sorted(sources.read_openpi(str(tmp_path))) == sorted(flat)


def test_bad_input_one_line_and_nothing_written(tmp_path):
  out = tmp_path / "out"
  bv = _flat(mapping.PALIGEMMA)

  def fails(kind, src, match, *extra):
    with pytest.raises(SystemExit, match=match) as e:
      _import_cli(kind, src, str(out), *extra)
    assert "\n" not in str(e.value)
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]

  (tmp_path / "empty").mkdir()
  fails("openpi", str(tmp_path / "empty"), "is not an openpi checkpoint: expected an orbax 'params'")
  (tmp_path / "notes.txt").write_text("hello")
  fails("paligemma", str(tmp_path / "notes.txt"), "is not a big_vision PaliGemma checkpoint")
  fails("paligemma", str(tmp_path / "missing.npz"), "not found")
  np.savez(tmp_path / "other.npz", w=np.zeros(3))
  fails("paligemma", str(tmp_path / "other.npz"), "no img/... or llm/... arrays")
  src = _write_source(mapping.PALIGEMMA, tmp_path)
  # Another size: the tiny checkpoint into the full-size base.
  with pytest.raises(SystemExit, match=r"'img/embedding/kernel' has shape \(8, 8, 3, 32\), "
                     r"expected \(14, 14, 3, 1152\) for model 'base'"):
    cli.main(["import-weights", "--from", "paligemma", src, "--out", str(out)])
  assert not out.exists()
  # Another architecture: a model without SigLIP's biases.
  with pytest.raises(ValueError, match="vit_bias"):
    convert.convert(mapping.PALIGEMMA, bv, get_config("tiny"))
  missing = {k: v for k, v in bv.items() if k != "llm/final_norm/scale"}
  fails("paligemma", _write_source(mapping.PALIGEMMA, tmp_path, missing, "missing"),
        r"missing tensor 'llm/final_norm/scale' \(expected shape \(64,\)")
  bad = dict(bv, **{"llm/layers/mlp/linear": bv["llm/layers/mlp/linear"].transpose(0, 2, 1)})
  fails("paligemma", _write_source(mapping.PALIGEMMA, tmp_path, bad, "bad"),
        r"'llm/layers/mlp/linear' has shape \(2, 64, 128\), expected \(2, 128, 64\)")
  ints = dict(bv, **{"llm/final_norm/scale": np.zeros(64, np.int32)})
  fails("paligemma", _write_source(mapping.PALIGEMMA, tmp_path, ints, "ints"), "has dtype int32, expected a float")
  fails("paligemma", src, "FIELD=VALUE", "--set", "widht=3")
  # An existing --out is left alone; --init-from with another model names the parameter.
  _import_cli("paligemma", src, str(out))
  with pytest.raises(SystemExit, match="exists"):
    _import_cli("paligemma", src, str(out))
  with pytest.raises(ValueError, match=r"vit/patch was imported with shape \(192, 32\)"):
    convert.load_into(str(out), None, CFG.replace(patch_size=16))
  with pytest.raises(FileNotFoundError, match="not an imported-weights directory"):
    convert.load_into(str(tmp_path), None, CFG)


def test_full_size_tables_from_shapes_only():
  """The tables at full size (pi0.5 / pi0 / PaliGemma-3B into base), planned from the
  checkpoints' layouts and jax.eval_shape, no weights."""
  base = get_config("base")
  counts = {}
  for kind, variant in ((mapping.OPENPI, "pi05"), (mapping.OPENPI, "pi0"), (mapping.PALIGEMMA, "pi05")):
    src = mapping.expected_source(kind, base, variant)
    _, report = convert.plan(kind, {k: (s, np.dtype("float32")) for k, s in src.items()}, base)
    counts[report.variant] = (report.counts()["mapped"], report.counts()["fresh"],
                              report.counts()["unused"])
    assert report.counts()["source_tensors_read"] + report.counts()["unused"] == len(src)
  assert counts == {"pi05": (47, 16, 0), "pi0": (40, 23, 6), "paligemma": (28, 35, 0)}


@pytest.mark.slow
def test_base_from_imported_fixture_trains(tmp_path):
  out = str(tmp_path / "imported")
  _import_cli(mapping.OPENPI, _write_source(mapping.OPENPI, tmp_path), out)
  cfg = TrainConfig(name="init_from", model=CFG.replace(context="none", context_frames=1),
                    data=DataConfig(path="", batch_size=1), steps=2, mesh=(1, 1),
                    optim=optim.OptimConfig(lr=1e-3, warmup_steps=1, freeze_vlm_steps=1),
                    log_every=1, ckpt_every=2, progress=False, async_checkpoints=False,
                    run_dir=str(tmp_path / "run"), init_from=out)
  last = loop.train(cfg)
  assert np.isfinite(last["loss"]) and last["loss"] > 0
  with open(os.path.join(out, convert.REPORT)) as f:
    assert json.load(f)["variant"] == "pi05"
