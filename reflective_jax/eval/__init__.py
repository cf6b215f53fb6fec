"""Batched evaluation: ``policies`` (the plug-in interface, the VLA adapter, the
scripted expert), ``rollout`` (one jitted scan-of-vmap per batch of episodes, latency),
``suites`` (nominal, plus, plus-hard, calib; deterministic instances), ``probe``
(does a checkpoint read its context?), ``report`` (Wilson
intervals, JSON/Markdown/GIFs, ``compare``), ``run`` (``reflective-jax eval``)."""
