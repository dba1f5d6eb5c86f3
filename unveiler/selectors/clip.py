"""The ``clip`` selector: the paper's CLIP-Grounding baseline (Section V-A), grounding by appearance.

CLIP (``transformers``' ``CLIPModel``, extra ``unveiler[clip]``) embeds the target reference and
one view of every visible object; the object that looks most like the target is the one to go
for. The rule that turns similarities into a removal distribution:

    s_i = cos(f(view_i), f(reference))                  (image-to-image)
    s_i = (s_i + cos(f(view_i), g(prompt))) / 2         (with a text prompt naming the target)
    p_i = softmax(s_i * logit_scale)                    (logit_scale: the model's own, 100 for OpenAI's)

and the selection is the argmax. So the baseline grasps whatever it grounds as the target: when
the target is visible and looks like its reference, that is the target; when it is hidden, the
most target-like object in view, which is often, not always, one lying on it. There is no
spatial reasoning about what blocks what; that is what the baseline measures.

Views, both at the heightmap's pixel size so an object's size is kept: a ``window_px`` square
around each object's centroid, the object alone (:func:`unveiler.perception.object_crops`,
``"centred"``), as a grey image of heights (0 m black, ``max_height`` white); the reference is
pasted in the centre of a square of the same side. Image-to-image similarity uses these depth
views because the target reference is a depth crop; the text prompt is compared with colour
views of the objects when the observation has colour, else with the depth views.

Weights load from a local directory only (a model saved with ``save_pretrained``, e.g.
``openai/clip-vit-base-patch32`` downloaded once elsewhere), given as ``model_dir`` or in the
``UNVEILER_CLIP_DIR`` environment variable; :func:`build_tiny_clip` writes a tiny randomly
initialised model for tests and offline demos, whose selections are no better than chance.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.registry import register_selector
from unveiler.core.seeding import torch_state_kept
from unveiler.core.types import Observation, Selection
from unveiler.core.validation import OptionError, integer, positive_number
from unveiler.perception import object_crops

ENV_VAR = "UNVEILER_CLIP_DIR"
TOKENIZER_FILES = ("tokenizer.json", "vocab.json")
INSTALL_HINT = "pip install 'unveiler[clip]'"


class ClipUnavailableError(RuntimeError):
    """The CLIP selector cannot be built: transformers is missing or no local weights were given."""


def _transformers():
    try:
        import transformers
    except ImportError as exc:
        raise ClipUnavailableError(f"the clip selector needs transformers: {INSTALL_HINT}") from exc
    return transformers


def depth_image(heights: np.ndarray, max_height: float) -> np.ndarray:
    """(h, w) heights in metres -> (h, w, 3) uint8 grey image, 0 m black, ``max_height`` white."""
    grey = np.clip(np.asarray(heights, dtype=np.float32) / max_height, 0.0, 1.0) * 255.0
    return np.repeat(np.rint(grey).astype(np.uint8)[..., None], 3, axis=-1)


def reference_view(reference: np.ndarray, window_px: int) -> np.ndarray:
    """The target reference ((h, w) heights, metres) centred in a ``window_px`` square of zeros
    (cropped about its centre if larger): the same framing as the objects' centred views."""
    reference = np.asarray(reference, dtype=np.float32)
    h, w = reference.shape
    top, left = (h - window_px) // 2, (w - window_px) // 2
    reference = reference[max(top, 0) : max(top, 0) + window_px, max(left, 0) : max(left, 0) + window_px]
    h, w = reference.shape
    square = np.zeros((window_px, window_px), dtype=np.float32)
    r, c = (window_px - h) // 2, (window_px - w) // 2
    square[r : r + h, c : c + w] = reference
    return square


def _image_processor_class(transformers):
    # transformers 5 has a torchvision backend (not installed here, see DESIGN) and a PIL one;
    # 4.x has only CLIPImageProcessor.
    return getattr(transformers, "CLIPImageProcessorPil", transformers.CLIPImageProcessor)


@contextlib.contextmanager
def _pil_backend_quietly(transformers):
    # transformers 5 warns that it falls back to the PIL backend even when that class is asked
    # for by name; the fallback is the intended backend here, so that warning is hidden.
    logging = transformers.utils.logging
    level = logging.get_verbosity()
    logging.set_verbosity_error()
    try:
        yield _image_processor_class(transformers)
    finally:
        logging.set_verbosity(level)


@register_selector("clip")
class ClipSelector:
    """CLIP-Grounding as a Selector (module docstring for the rule).

    Args:
        model_dir: a local directory with a saved CLIP model and its image processor (and
            tokenizer, when ``prompt`` is given); None reads ``UNVEILER_CLIP_DIR``.
        prompt: optional text naming the target, e.g. ``"a photo of a mug"``.
        window_px: side of each object's view in heightmap pixels (48 = 0.24 m at 5 mm).
        max_height: metres shown as white in the depth views.

    torch's thread count is the caller's (``torch.set_num_threads``); the constructor leaves it.

    Attributes:
        network: the CLIP model (named like the learned selectors' networks, which is what the
            reports count parameters of).
    """

    def __init__(
        self,
        model_dir: str | os.PathLike[str] | None = None,
        prompt: str | None = None,
        window_px: int = 48,
        max_height: float = 0.30,
    ) -> None:
        window_px, max_height = integer("window_px", window_px, minimum=8), positive_number("max_height (metres)", max_height)
        if model_dir is not None and not isinstance(model_dir, (str, os.PathLike)):
            raise OptionError(f"model_dir must be a folder path (text), got {model_dir!r} ({type(model_dir).__name__})")
        transformers = _transformers()
        import torch

        model_dir = model_dir or os.environ.get(ENV_VAR)
        if not model_dir:
            raise ClipUnavailableError(
                f"the clip selector needs local CLIP weights: pass model_dir=DIR (a model saved with save_pretrained, "
                f"e.g. openai/clip-vit-base-patch32) or set {ENV_VAR}; nothing is downloaded at run time. "
                "For an offline test model: unveiler tiny-clip --out DIR"
            )
        path = Path(model_dir)
        if not (path / "config.json").is_file():
            raise ClipUnavailableError(f"{path}: not a saved CLIP model directory (no config.json)")
        if prompt is not None and not (isinstance(prompt, str) and prompt.strip()):
            raise ValueError(f"prompt must be a non-empty string or None, got {prompt!r}")
        self._torch = torch
        transformers.utils.logging.disable_progress_bar()
        self.network = transformers.CLIPModel.from_pretrained(path, local_files_only=True).eval()
        with _pil_backend_quietly(transformers) as processor_class:
            self.processor = processor_class.from_pretrained(path, local_files_only=True)
        self.logit_scale = float(self.network.logit_scale.detach().exp())
        self.model_dir, self.prompt = str(path), prompt
        self.window_px, self.max_height = int(window_px), float(max_height)
        self._text_features = None
        if prompt is not None:
            # Checked by hand: transformers 5 builds an empty tokenizer (every word unknown)
            # from a directory without tokenizer files instead of failing.
            if not any((path / name).is_file() for name in TOKENIZER_FILES):
                raise ClipUnavailableError(f"{path}: a text prompt needs the model's tokenizer files (one of {list(TOKENIZER_FILES)})")
            tokenizer = transformers.AutoTokenizer.from_pretrained(path, local_files_only=True)
            tokens = tokenizer([prompt], padding=True, return_tensors="pt")
            with torch.inference_mode():
                self._text_features = self._normalised(self.network.get_text_features(**tokens))

    def _normalised(self, output: Any):
        # transformers 5 returns a model output with the projection in pooler_output; 4.x a tensor.
        features = output if isinstance(output, self._torch.Tensor) else output.pooler_output
        return self._torch.nn.functional.normalize(features, dim=-1)

    def _embed(self, images: list[np.ndarray]):
        pixels = self.processor(images=images, return_tensors="pt")["pixel_values"]
        with self._torch.inference_mode():
            return self._normalised(self.network.get_image_features(pixel_values=pixels))

    def _colour_views(self, obs: Observation) -> list[np.ndarray]:
        if obs.color is None:
            raise ValueError("the clip selector's colour views need an observation with a colour image")
        channels = [
            object_crops(obs.color[..., ch].astype(np.float32), obs.masks, size=self.window_px, mode="centred", window_px=self.window_px) for ch in range(3)
        ]
        return list(np.stack(channels, axis=-1).clip(0, 255).astype(np.uint8))

    def select(self, obs: Observation) -> Selection:
        heights = object_crops(obs.heightmap, obs.masks, size=self.window_px, mode="centred", window_px=self.window_px)
        depth_views = [depth_image(h, self.max_height) for h in heights]
        reference = depth_image(reference_view(obs.target_reference, self.window_px), self.max_height)
        features = self._embed([reference, *depth_views])
        similarity = (features[1:] @ features[0]).double().numpy()
        info: dict[str, Any] = {"rule": "clip", "model_dir": self.model_dir, "image_similarity": similarity.round(4).tolist()}
        if self._text_features is not None:
            views = self._colour_views(obs) if obs.color is not None else depth_views
            text = (self._embed(views) @ self._text_features[0]).double().numpy()
            info["text_similarity"] = text.round(4).tolist()
            similarity = (similarity + text) / 2.0
        logits = similarity * self.logit_scale
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        return Selection(probs=probs, index=int(np.argmax(probs)), scores=similarity, info=info)


def build_tiny_clip(out: str | os.PathLike[str], seed: int = 0, image_size: int = 32, with_tokenizer: bool = True) -> Path:
    """Write a tiny randomly initialised CLIP model (about 0.1 M parameters), its image
    processor and (optionally) a character-level tokenizer to ``out``, loadable offline by
    :class:`ClipSelector`. Its embeddings carry no meaning: it exercises the pipeline, it does
    not ground anything. Returns the directory."""
    transformers = _transformers()
    import json

    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # A vocabulary of single characters and the two special tokens: enough for any lower-case
    # ASCII prompt, written as the vocab.json / merges.txt pair CLIPTokenizer reads.
    characters = [chr(c) for c in range(ord("a"), ord("z") + 1)] + [str(d) for d in range(10)]
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in characters:
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    # initializer_factor 10: at CLIP's own initial scale a tiny random model maps every image
    # to nearly the same embedding (cosines above 0.99), which would test nothing.
    sizes = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, initializer_factor=10.0)
    text = transformers.CLIPTextConfig(vocab_size=len(vocab), max_position_embeddings=77, bos_token_id=0, eos_token_id=1, pad_token_id=1, **sizes)
    vision = transformers.CLIPVisionConfig(image_size=image_size, patch_size=8, **sizes)
    config = transformers.CLIPConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), projection_dim=16, initializer_factor=10.0)
    transformers.utils.logging.disable_progress_bar()
    with torch_state_kept():  # a seeded initialisation that leaves the caller's random state as it was
        torch.manual_seed(seed)
        model = transformers.CLIPModel(config)
    model.save_pretrained(out)
    with _pil_backend_quietly(transformers) as processor_class:
        processor_class(size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}).save_pretrained(out)
    if with_tokenizer:
        (out / "vocab.json").write_text(json.dumps(vocab))
        (out / "merges.txt").write_text("#version: 0.2\n")
        transformers.CLIPTokenizer(str(out / "vocab.json"), str(out / "merges.txt"), unk_token="<|endoftext|>", pad_token="<|endoftext|>").save_pretrained(out)
    return out
