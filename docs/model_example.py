"""The model API in one page: build a config, init params, compute the loss, and run
one observe/act/commit cycle with the KV cache carried as explicit state."""

import reflective_jax  # noqa: F401  (sets XLA flags before jax is imported)
import jax
import numpy as np

from reflective_jax.model import batch, cache, configs, policy

cfg = configs.get_config("tiny", context_frames=4)        # or "small", "base"; with_context(cfg, "OA")
params = policy.init(cfg, jax.random.key(0))
print(f"{cfg.name}: {policy.param_count(cfg):,} parameters")

# Training: all K targets supervised in one block-causal forward pass.
example = batch.fake_batch(cfg, batch_size=2)             # a Batch, see reflective_jax/model/batch.py
loss, metrics = jax.jit(lambda p, b, r: policy.loss(cfg, p, b, r))(params, example, jax.random.key(1))
print("loss", float(loss), {k: round(float(v), 3) for k, v in metrics.items()})

# Inference: reset -> observe -> act -> (execute) -> commit, the cache is a pytree in and out.
B = 2
images = np.zeros((B, len(cfg.cameras), cfg.image_size, cfg.image_size, 3), np.uint8)
proprio = np.zeros((B, cfg.proprio_dim), np.float32)
tokens, token_mask = example.tokens, example.token_mask
kv = cache.reset(cfg, B)
obs = policy.encode_observation(cfg, params, images, proprio)
kv = cache.observe(cfg, params, kv, obs, tokens, token_mask, frame_step=np.zeros((B,), np.int32))
noise = jax.random.normal(jax.random.key(2), (B, cfg.chunk, cfg.action_dim))
chunk = cache.act(cfg, params, kv, noise, num_steps=10)   # normalised actions [B, C, A]
next_obs = policy.encode_observation(cfg, params, images, proprio)  # O_{t+C} after executing
kv = cache.commit(cfg, params, kv, chunk, next_obs)
print("action chunk", chunk.shape)
