"""The five-line client: one chunk of actions from ``reflective-jax serve`` with openpi-client
(``pip install --no-deps openpi-client==0.1.2``; it works with numpy 2).

  reflective-jax serve --run-dir runs/reflective_k8 --port 8000 &
  python examples/serve_client.py ws://localhost:8000
"""

import sys

import numpy as np
from openpi_client import websocket_client_policy

policy = websocket_client_policy.WebsocketClientPolicy(sys.argv[1] if len(sys.argv) > 1 else "ws://localhost:8000")
meta = policy.get_server_metadata()                   # action_horizon, image_size, context_frames, ...
image = np.zeros((*meta["image_size"], 3), np.uint8)  # any size: the server resizes with padding
obs = {"observation/image": image, "observation/wrist_image": image,
       "observation/state": np.zeros(meta["proprio_dim"], np.float32), "prompt": "put the red cube in the bowl"}
print(policy.infer(obs)["actions"])                   # float32 [H, action_dim], robot units
