"""Batched evaluation (issue 6): ``policies`` (the plug-in interface, the VLA adapter, the
scripted expert), ``rollout`` (one jitted scan-of-vmap per batch of episodes, latency),
``suites`` (nominal, plus, plus-hard; deterministic instances), ``report`` (Wilson
intervals, JSON/Markdown/GIFs, ``compare``), ``run`` (``reflective-jax eval``)."""
