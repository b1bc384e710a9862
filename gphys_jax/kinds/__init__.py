"""Model kinds: each a `ModelKind` object in its own module, registered by name in `MODEL_KINDS`.

  'ours', 'ours-depth'  `ours`: the paper's model (RGB-D or depth -> 3D scene memory -> detector +
                        object-centric dynamics on 3D crops)
  'xyz'                 `xyz`: an MLP on object poses
  '2d-multiview'        `multiview`: object-centred image patches per view

A kind declares what it has (`rollout_mode`, `has_detector`, `has_view_prediction`, `needs_object_poses`,
`push_frame_field`, `input`); callers ask it (`kind_of(cfg).has_detector`) instead of naming kinds, so a
kind added with `register_kind` is handled wherever its declarations say. Importing this package
registers the four; `core` holds what they share (ModelConfig, Params, SceneState, dispatch).
"""
from .core import MODEL_KINDS, ModelKind, kind_of, register_kind
from . import ours  # noqa: F401,E402  (each registers its kinds, in the paper's order)
from . import xyz  # noqa: F401
from . import multiview  # noqa: F401

__all__ = ["MODEL_KINDS", "ModelKind", "kind_of", "register_kind"]
