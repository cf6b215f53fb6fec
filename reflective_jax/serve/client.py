"""A minimal synchronous client of the serving protocol, behaving as openpi-client's
``WebsocketClientPolicy`` (which needs numpy<2): connect, read the metadata frame, then
one ``infer(obs)`` per chunk; a text reply is the server's error and raises. Used by the
examples, the load benchmark and the tests where openpi-client is not installed."""

from __future__ import annotations

from websockets.sync import client as ws_client

from reflective_jax.serve import protocol


class ServerError(RuntimeError):
  """The server answered with a text frame (its error message)."""


class Client:
  def __init__(self, uri: str, open_timeout: float = 30.0):
    self.uri = uri if uri.startswith("ws") else f"ws://{uri}"
    self.ws = ws_client.connect(self.uri, compression=None, max_size=None,
                                open_timeout=open_timeout, legacy=True)
    self.metadata = protocol.unpackb(self.ws.recv())

  def get_server_metadata(self) -> dict:
    return self.metadata

  def infer(self, obs: dict) -> dict:
    """Sends one observation; returns the reply dict ("actions" f32[H, A], ...)."""
    self.ws.send(protocol.packb(obs))
    return self.receive()

  def receive(self) -> dict:
    reply = self.ws.recv()
    if isinstance(reply, str):
      raise ServerError(reply)
    return protocol.unpackb(reply)

  def close(self) -> None:
    self.ws.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
