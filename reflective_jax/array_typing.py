"""The one shape-annotation shim of the project (jaxtyping), imported as ``at``.

Dimension letters used across the package:

  B  batch (examples or episodes)      K  frames per example (context length)
  L  tokens in a packed sequence       S  keys/values (cache length)
  C  action-chunk horizon              A  action dims (padded to the config's max)
  P  proprio dims                      N  cameras
  H, W  image height, width            T  language tokens / episode steps
  D  model width                       Hq, Hkv  query / key-value heads
  E  head dim                          X  layers

Annotations document shapes and dtypes; they are not checked at run time (the tests
check shapes through the functions' outputs).
"""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree, Shaped, UInt8, Key

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "PyTree", "Shaped", "UInt8", "Key"]
