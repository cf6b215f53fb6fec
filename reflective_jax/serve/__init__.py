"""``reflective-jax serve``: a trained policy behind openpi's websocket protocol, one
KV-cached context per session, batched across sessions (protocol, sessions, server,
client)."""
