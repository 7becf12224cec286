"""What a dataset sequence file holds: its keys (dtype, shape, meaning, background) and metadata.

On top of :mod:`data_gen.export`'s G-buffer, motion and camera keys a dataset file has the
shading layers (:data:`SHADING_KEYS`, :mod:`data_gen.shading_model`), more camera keys
(:data:`EXTRA_FRAME_KEYS`) and, with ``lowres = f``, decimated copies of some layers
(:data:`LOWRES_KEYS`, :func:`decimate`, :func:`lowres_jitter`). :func:`sequence_layout` lists
every key of a file; :func:`sequence_metadata` is its string metadata. The README's "Datasets"
section documents every key.
"""

from __future__ import annotations

import json

import torch

import tctorch
from tctorch.utils.data import SEQUENCE_FORMAT_VERSION

from .export import CAMERA_KEYS, CONVENTIONS, IMAGE_KEYS
from .shading_model import SHADING_MODEL

FORMAT = "tctorch-dataset-sequence"  # metadata "format" of a dataset sequence file
FORMAT_VERSION = SEQUENCE_FORMAT_VERSION  # version written here (2: area lights integrated, see
#                                          tctorch.utils.data.OLD_FORMAT_NOTES for what 1 meant)
FLOAT16_LAYERS = ("noisy", "reference", "stable", "direct_noisy", "direct_reference", "ao_noisy",
                  "ao_reference", "history_length", "albedo", "normal")  # stored as float16 with compress
LOWRES_KEYS = ("noisy", "depth", "normal", "albedo", "hit", "object_id", "motion", "motion_forward",
               "prev_depth", "position", "object_coordinates")  # decimated with --lowres
MOTION_KEYS = ("motion", "motion_forward")  # pixel displacements: divided by the factor when decimated

# key -> (channels, meaning, background) of the shading layers a dataset file adds
SHADING_KEYS = {
    "noisy": (3, "1-sample shading: compose(albedo, direct_noisy, ao_noisy) (README, shading model)", "0"),
    "reference": (3, "converged shading: compose(albedo, direct_reference, ao_reference)", "0"),
    "stable": (3, "ReprojectionCache (alpha, history-length start-up) mean of noisy, reset at cuts", "0"),
    "history_length": (1, "frames accumulated in stable at this pixel (1 after a cache miss)", "1"),
    "direct_noisy": (3, "shadowed irradiance of all lights, area lights integrated with 1 light sample", "0"),
    "direct_reference": (3, "shadowed irradiance of all lights, area lights integrated with reference_samples",
                         "0"),
    "ao_noisy": (1, "ambient occlusion (1 = occluded) from 1 cosine-weighted ray", "0"),
    "ao_reference": (1, "ambient occlusion from reference_samples stratified rays", "0"),
}
# key -> (per-frame shape, dtype, meaning) of the camera keys a dataset file adds to export's
EXTRA_FRAME_KEYS = {
    "cut": ((), torch.bool, "True at frame 0 and where the camera cuts (no history from frame t-1)"),
    "scene_frame": ((), torch.int64, "frame index on the scene clock (time = scene_frame / fps)"),
    "world_from_view": ((4, 4), torch.float64, "view -> world (inverse of view_from_world)"),
    "clip_from_view": ((4, 4), torch.float64, "view -> clip, no jitter (tctorch.Camera.clip_from_view)"),
    "clip_from_world_jittered": ((4, 4), torch.float64, "world -> clip with this frame's jitter"),
    "prev_view_from_world": ((4, 4), torch.float64, "camera that motion / prev_depth refer to (scene frame - 1)"),
    "prev_clip_from_world": ((4, 4), torch.float64, "clip of that camera, no jitter"),
    "next_view_from_world": ((4, 4), torch.float64, "camera that motion_forward refers to (scene frame + 1)"),
    "next_clip_from_world": ((4, 4), torch.float64, "clip of that camera, no jitter"),
}


def sequence_layout(settings) -> dict[str, dict]:
    """Every key of a dataset sequence file: ``{key: {"dtype", "shape", "meaning", "background"}}``.

    ``settings`` is a :class:`data_gen.dataset.DatasetSettings` (``frames``, ``width``,
    ``height``, ``compress``, ``lowres``). ``dtype`` is a torch dtype; the first dim of every key
    is ``T`` (all keys are per frame).
    """
    t, h, w = settings.frames, settings.height, settings.width
    half = settings.compress

    def img_dtype(k, dtype):
        return torch.float16 if half and k in FLOAT16_LAYERS else dtype

    out: dict[str, dict] = {}
    for k, (c, dtype, meaning, bg) in IMAGE_KEYS.items():
        out[k] = {"dtype": img_dtype(k, dtype), "shape": (t, c, h, w), "meaning": meaning, "background": bg}
    for k, (c, meaning, bg) in SHADING_KEYS.items():
        out[k] = {"dtype": img_dtype(k, torch.float32), "shape": (t, c, h, w), "meaning": meaning,
                  "background": bg}
    for k, (shape, dtype, meaning) in {**CAMERA_KEYS, **EXTRA_FRAME_KEYS}.items():
        out[k] = {"dtype": dtype, "shape": (t, *shape), "meaning": meaning, "background": "--"}
    f = settings.lowres
    if f:
        for k in LOWRES_KEYS:
            src = out[k]
            out[f"lowres{f}_{k}"] = {
                "dtype": src["dtype"], "shape": (t, src["shape"][1], h // f, w // f),
                "meaning": f"{k} decimated by {f} (pixel (f i + f//2, f j + f//2))"
                           + (f", divided by {f} (low-res pixels)" if k in MOTION_KEYS else ""),
                "background": src["background"]}
        out[f"lowres{f}_jitter"] = {"dtype": torch.float64, "shape": (t, 2), "background": "--",
                                    "meaning": "jitter of the decimated image in its own pixels"}
        out[f"lowres{f}_intrinsics"] = {"dtype": torch.float64, "shape": (t, 3, 3), "background": "--",
                                        "meaning": "K of the decimated image (K with rows 0-1 divided by f)"}
    return out


def decimate(x: torch.Tensor, f: int) -> torch.Tensor:
    """Pixel ``(f i + f // 2, f j + f // 2)`` of every ``f x f`` block of ``(C, H, W)``."""
    o = f // 2
    return x[:, o::f, o::f].contiguous()


def lowres_jitter(jitter: torch.Tensor, factor: int) -> torch.Tensor:
    """Jitter ``(..., 2)`` of the decimated image, in its own pixels.

    The decimated pixel ``(i, j)`` is high-res pixel ``(f i + o, f j + o)`` (``o = f // 2``),
    whose ray passes through ``x = f j + o + 0.5 + jx``, i.e. low-res ``x / f = j + 0.5 +
    ((o + 0.5) / f - 0.5 + jx / f)``: exactly a low-res render with that jitter.

    >>> lowres_jitter(torch.zeros(2, dtype=torch.float64), 2).tolist()
    [0.25, 0.25]
    """
    o = factor // 2
    return jitter / factor + ((o + 0.5) / factor - 0.5)


def _layers_json(layout: dict[str, dict]) -> str:
    return json.dumps({k: {"dtype": str(v["dtype"]).replace("torch.", ""), "shape": list(v["shape"]),
                           "meaning": v["meaning"], "background": v["background"]}
                       for k, v in sorted(layout.items())}, sort_keys=True, separators=(",", ":"))


def _lights_json(scene) -> str:
    out = []
    for li in scene.lights:
        d = {"type": type(li).__name__}
        for k, v in vars(li).items():
            d[k] = v.tolist() if hasattr(v, "tolist") else v
        out.append(d)
    return json.dumps(out, sort_keys=True, separators=(",", ":"))


def sequence_metadata(spec, scene, layout: dict[str, dict]) -> dict[str, str]:
    """The string metadata of the file of ``spec`` (a :class:`data_gen.dataset.SequenceSpec`).

    ``scene`` is its :class:`~data_gen.scene.Scene`, ``layout`` its :func:`sequence_layout`.
    Every value is part of the file's bytes; none depends on the time or the machine. The module
    paths in ``seeds`` and ``created_by`` are the public names they were written with (both
    still import from :mod:`data_gen.dataset`), kept so that files stay byte-identical.
    """
    s = spec.settings
    extra = {"scene_sha256": spec.scene_sha256} if spec.scene_sha256 else {}  # a scene file's content hash
    return {
        **extra,
        "format": FORMAT, "format_version": str(FORMAT_VERSION),
        "scene": spec.scene, "sequence_index": str(spec.index), "seed": str(spec.seed),
        "base_seed": str(s.seed), "start_frame": str(spec.start_frame),
        "scene_frames": json.dumps(spec.scene_frames()), "cuts": json.dumps(list(spec.cuts)),
        "frames": str(s.frames), "width": str(s.width), "height": str(s.height),
        "size": f"{s.width}x{s.height}", "fps": repr(float(scene.fps)),
        "jitter": "true" if s.jitter else "false",
        "code_version": spec.code_version, "tctorch_version": tctorch.__version__,
        "settings": json.dumps(s.sequence_json(), sort_keys=True, separators=(",", ":")),
        "settings_hash": spec.settings_hash,
        "conventions": CONVENTIONS + "; cut[t] True: frame t does not continue frame t-1 (motion and "
                       "prev_depth still refer to the camera of scene frame - 1, not to frame t-1 of the file)",
        "shading_model": SHADING_MODEL, "lights": _lights_json(scene),
        "ambient": repr(float(s.ambient)), "alpha": repr(float(s.alpha)),
        "reference_samples": str(s.reference_samples),
        "seeds": "per frame t: derive_seed(seed, purpose, t[, light]) with purpose in "
                 "shadow, shadow-reference, ao, ao-reference (data_gen.dataset.derive_seed)",
        "layers": _layers_json(layout),
        "created_by": "data_gen.dataset.generate_sequence",
    }


__all__ = ["EXTRA_FRAME_KEYS", "FLOAT16_LAYERS", "FORMAT", "FORMAT_VERSION", "LOWRES_KEYS", "MOTION_KEYS",
           "SHADING_KEYS", "decimate", "lowres_jitter", "sequence_layout", "sequence_metadata"]
