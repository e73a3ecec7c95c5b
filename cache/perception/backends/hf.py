"""The ``hf`` backend: real models through ``transformers``.

* captions: a BLIP-family captioner (``AutoModelForImageTextToText``, e.g.
  ``Salesforce/blip-image-captioning-base``);
* view features: by default the captioner's vision encoder's pooled output; with
  ``feature_model`` (``--feature-model``) a ViT or CLIP vision model instead, by hub id or local
  folder: a ViT (``model_type`` ``vit``, e.g. ``google/vit-base-patch16-224``, the ViT-B/16 of
  VLN-DUET's features) gives the [CLS] token after the final layer norm (``last_hidden_state[:,
  0]``, timm's pre-logits feature, what DUET's files hold), a CLIP (``clip`` or
  ``clip_vision_model``) its projected image embedding (``image_embeds``); images go through the
  model's own (PIL-based) image processor;
* detections: Grounding-DINO (``AutoModelForZeroShotObjectDetection``, e.g.
  ``IDEA-Research/grounding-dino-tiny``) over the vocabulary, packed into prompts of at most
  ``max_text_len`` tokens (``"chair . stool . ... ."``); a box is kept when its best token
  probability reaches ``det_box_threshold`` and is attributed to every label whose token span
  reaches ``det_text_threshold`` (at most ``max_per_label`` boxes per label and view);
* masks: Grounded-SAM as in the paper's appendix: Grounding-DINO with "the floor, the ground,
  the carpet" (box/text thresholds 0.25/0.3) and "the door frame" (box threshold 0.3), then SAM
  (``AutoModelForMaskGeneration``, e.g. ``facebook/sam-vit-huge``) turns each box into a mask;
  the floor mask is the union of the floor boxes' masks, the door mask likewise, and the door
  boxes themselves are stored for FREE;
* images: the views the models looked at (``cache.perception.images``, the same as ``sim``'s);
* objects: unavailable (no object proposals with features; use ``sim`` or ``duet-hdf5``).

Models are named by hub id or local folder and loaded lazily, once per process, on ``device``
(``auto``: CUDA when available). A local folder that does not exist, or an id that cannot be
loaded, is a ``ModelLoadError``; an image of a size other than the configured one is an
``ImageSizeError``. The spec records each model's id and revision (a content hash for a local
folder), every threshold and prompt, so the catalogue says exactly what produced a shard.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cache.perception import rle
from cache.perception.backends.base import ViewpointOutput, register_backend
from cache.perception.errors import BackendError, ImageSizeError, ModelLoadError
from cache.perception.images import ImageSource
from cache.perception.inputs import ScanContext
from cache.perception.types import (
    ALL_KINDS,
    CAPTIONS,
    DETECTIONS,
    FEATURES,
    IMAGES,
    MASKS,
    OBJECTS,
    VIEW_HEIGHT,
    VIEW_WIDTH,
    Detection,
    ViewMasks,
)

HF_VERSION = "hf-v2"  # v2: detections carry no object id (the schema lost obj_id)
DEFAULT_CAPTIONER = "Salesforce/blip-image-captioning-base"
DEFAULT_DETECTOR = "IDEA-Research/grounding-dino-tiny"
DEFAULT_SEGMENTER = "facebook/sam-vit-huge"
FLOOR_PROMPT = "the floor, the ground, the carpet"
DOOR_PROMPT = "the door frame"
NO_IMAGES = ("the hf backend needs images; this world has none (real REVERIE data ships no "
             "views): use --backend sim")
NO_OBJECTS = ("the hf backend makes no per-object features (no object proposals); use --backend "
              "sim, or --backend duet-hdf5 --obj-features FILE for VLN-DUET's")
#: What the feature model's vector is, by model family.
FEATURE_OUTPUT = {"vit": "last_hidden_state[:, 0] (CLS after the final layer norm)",
                  "clip": "image_embeds (CLS after post_layernorm, visual projection)"}


def _folder_revision(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(x for x in path.rglob("*") if x.is_file()):
        h.update(str(p.relative_to(path)).encode())
        h.update(b"\0")
        with p.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return "sha256:" + h.hexdigest()[:12]


def resolve_model(spec: str, role: str) -> tuple[str, str]:
    """(what to pass to from_pretrained, revision) for a model id or local folder."""
    p = Path(spec).expanduser()
    if p.exists():
        if not (p.is_dir() and (p / "config.json").is_file()):
            raise ModelLoadError(f"{role} model {spec}: not a model folder (no config.json)")
        return str(p.resolve()), _folder_revision(p)
    looks_local = spec.startswith(("/", "./", "../", "~")) or spec.count("/") != 1
    if looks_local:
        raise ModelLoadError(f"{role} model path {spec} does not exist; pass a local model "
                             f"folder or a hub id (org/name)")
    return _resolve_hub_id(spec, role)


def _resolve_hub_id(spec: str, role: str) -> tuple[str, str]:
    """A hub id: its snapshot in the local Hugging Face cache when there is one (then loaded
    as a local folder), else the id itself (``check_hub_reachable`` before loading it)."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return spec, "hub:unpinned"
    cached = try_to_load_from_cache(spec, "config.json")
    if isinstance(cached, str):
        folder = Path(cached).parent
        return str(folder), _folder_revision(folder)
    return spec, "hub:unpinned"


def check_hub_reachable(spec: str, role: str) -> None:
    """Before a hub id is downloaded: offline (``HF_HUB_OFFLINE``, or no connection to the
    hub's endpoint) is a ModelLoadError now, with the fix, instead of about a minute of
    download retries ending in a traceback."""
    try:
        from huggingface_hub import constants
    except ImportError:
        return
    fix = (f"download it where there is network (`huggingface-cli download {spec} "
           f"--local-dir DIR`) and pass DIR as the {role} model")
    if constants.HF_HUB_OFFLINE:
        raise ModelLoadError(f"{role} model {spec}: not in the local Hugging Face cache and "
                             f"HF_HUB_OFFLINE is set; {fix}")
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(constants.ENDPOINT)
    host = url.hostname or ""
    try:
        socket.create_connection((host, url.port or (443 if url.scheme == "https" else 80)),
                                 timeout=3).close()
    except OSError as e:
        raise ModelLoadError(f"{role} model {spec}: not in the local Hugging Face cache and the "
                             f"model hub {host} cannot be reached ({e.strerror or e}); "
                             f"{fix}") from None


def _feature_family(src: str, rev: str) -> str:
    """``vit`` or ``clip``, from the feature model's config (a local folder's config.json, or the
    hub's); anything else is a ModelLoadError."""
    model_type = None
    if not rev.startswith("hub:"):
        import json

        model_type = json.loads((Path(src) / "config.json").read_text()).get("model_type")
    else:
        check_hub_reachable(src, "feature")
        try:
            from transformers import AutoConfig

            model_type = AutoConfig.from_pretrained(src).model_type
        except (OSError, ValueError, KeyError) as e:
            raise ModelLoadError(f"feature model {src!r} could not be loaded ({type(e).__name__}: "
                                 f"{str(e).splitlines()[0][:200]}); pass a local folder with "
                                 "--feature-model (weights cannot be downloaded offline)") from None
    if model_type == "vit":
        return "vit"
    if model_type in ("clip", "clip_vision_model"):
        return "clip"
    raise ModelLoadError(f"feature model {src!r} is a {model_type!r} model; --feature-model takes "
                         "a ViT (model_type vit) or CLIP (clip, clip_vision_model) vision model")


@register_backend("hf")
class HfBackend:
    """Real perception models (see the module docstring)."""

    name = "hf"

    def __init__(self, captioner: str = DEFAULT_CAPTIONER, detector: str = DEFAULT_DETECTOR,
                 segmenter: str = DEFAULT_SEGMENTER, device: str = "auto", batch_size: int = 12,
                 width: int = 64, height: int = 48, det_box_threshold: float = 0.25,
                 det_text_threshold: float = 0.25, floor_prompt: str = FLOOR_PROMPT,
                 floor_box_threshold: float = 0.25, floor_text_threshold: float = 0.3,
                 door_prompt: str = DOOR_PROMPT, door_box_threshold: float = 0.3,
                 door_text_threshold: float = 0.3, max_per_label: int = 5,
                 caption_max_tokens: int = 30, images: str | None = None,
                 images_width: int | None = None, images_height: int | None = None,
                 jpeg_quality: int = 90, feature_model: str | None = None) -> None:
        self.roles = {"captioner": captioner, "detector": detector, "segmenter": segmenter}
        if feature_model:
            self.roles["features"] = feature_model
        self.resolved = {r: resolve_model(s, r) for r, s in self.roles.items()}
        self.feature_family = _feature_family(*self.resolved["features"]) if feature_model \
            else None
        self._device = device
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise BackendError("hf: batch_size must be >= 1")
        self.width, self.height = int(width), int(height)
        self.image_source = ImageSource.make((self.width, self.height), images, images_width,
                                             images_height, jpeg_quality)
        self.th = {"det_box": det_box_threshold, "det_text": det_text_threshold,
                   "floor_box": floor_box_threshold, "floor_text": floor_text_threshold,
                   "door_box": door_box_threshold, "door_text": door_text_threshold}
        self.prompts = {"floor": floor_prompt, "door_frame": door_prompt,
                        "detection": "<label> . <label> . ... ."}
        self.max_per_label = int(max_per_label)
        self.caption_max_tokens = int(caption_max_tokens)
        self._models: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_models"] = {}
        return d

    @property
    def device(self) -> str:
        if self._device != "auto":
            return self._device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    # ---- provenance ------------------------------------------------------------------------
    def _model_spec(self, role: str) -> dict[str, str]:
        src, rev = self.resolved[role]
        return {"id": self.roles[role], "revision": rev}

    def kind_spec(self, kind: str) -> dict[str, Any]:
        if kind == OBJECTS:
            return {"backend": self.name, "kind": kind, "version": HF_VERSION, "models": {},
                    "thresholds": {}, "prompts": {}, "params": {}}
        if kind not in ALL_KINDS:
            raise BackendError(f"unknown kind {kind!r}")
        if kind == IMAGES:
            return self.image_source.spec(self.name)
        spec: dict[str, Any] = {"backend": self.name, "kind": kind, "version": HF_VERSION,
                                "models": {}, "thresholds": {}, "prompts": {},
                                "params": {"image_size": [self.width, self.height]}}
        if kind == FEATURES and self.feature_family is not None:
            spec["models"]["features"] = self._model_spec("features")
            spec["params"]["feature"] = FEATURE_OUTPUT[self.feature_family]
        elif kind in (CAPTIONS, FEATURES):
            spec["models"]["captioner"] = self._model_spec("captioner")
            if kind == CAPTIONS:
                spec["params"]["max_new_tokens"] = self.caption_max_tokens
            else:
                spec["params"]["feature"] = "vision_model.pooler_output"
        elif kind == DETECTIONS:
            spec["models"]["detector"] = self._model_spec("detector")
            spec["thresholds"] = {"box": self.th["det_box"], "text": self.th["det_text"]}
            spec["prompts"] = {"detection": self.prompts["detection"]}
            spec["params"]["max_per_label"] = self.max_per_label
        elif kind == MASKS:
            spec["models"]["detector"] = self._model_spec("detector")
            spec["models"]["segmenter"] = self._model_spec("segmenter")
            spec["thresholds"] = {k: v for k, v in self.th.items()
                                  if k.startswith(("floor", "door"))}
            spec["prompts"] = {"floor": self.prompts["floor"],
                               "door_frame": self.prompts["door_frame"]}
        return spec

    def unavailable(self, ctx: ScanContext, kind: str) -> str | None:
        if kind == IMAGES:
            return self.image_source.unavailable(ctx)
        if kind == OBJECTS:
            return NO_OBJECTS
        return None if ctx.has_images else NO_IMAGES

    def prepare(self, labels: Sequence[str], names: Sequence[str],
                workdir: Path | None = None) -> None:
        return None

    # ---- models ----------------------------------------------------------------------------
    def _load(self, role: str) -> tuple[Any, Any]:
        if role in self._models:
            return self._models[role]
        import torch
        from transformers import (
            AutoImageProcessor,
            AutoModelForImageTextToText,
            AutoModelForMaskGeneration,
            AutoModelForZeroShotObjectDetection,
            AutoProcessor,
            CLIPVisionModelWithProjection,
            ViTModel,
        )

        cls: Any = {"captioner": AutoModelForImageTextToText,
                    "detector": AutoModelForZeroShotObjectDetection,
                    "segmenter": AutoModelForMaskGeneration}.get(role)
        if role == "features":
            cls = ViTModel if self.feature_family == "vit" else CLIPVisionModelWithProjection
        src, rev = self.resolved[role]
        local = not rev.startswith("hub:")  # a local folder: never ask the Hub about it
        if not local:
            check_hub_reachable(src, role)
        kw: dict[str, Any] = {"add_pooling_layer": False} if cls is ViTModel else {}
        try:
            if role == "features":
                proc = AutoImageProcessor.from_pretrained(src, local_files_only=local)
            else:
                proc = AutoProcessor.from_pretrained(src, local_files_only=local)
            model = cls.from_pretrained(src, dtype=torch.float32, local_files_only=local, **kw)
            model = model.eval().to(self.device)
        except (OSError, ValueError, KeyError) as e:
            raise ModelLoadError(f"{role} model {self.roles[role]!r} could not be loaded "
                                 f"({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                                 "pass a local folder with --"
                                 f"{role} (weights cannot be downloaded offline)") from None
        self._models[role] = (proc, model)
        return proc, model

    # ---- one viewpoint ---------------------------------------------------------------------
    def perceive(self, ctx: ScanContext, viewpoint: str, kinds: frozenset[str],
                 labels: Sequence[str]) -> ViewpointOutput:
        views = self.image_source.views(ctx, viewpoint) if IMAGES in kinds else None
        model_kinds = kinds - {IMAGES}
        if not model_kinds:
            return ViewpointOutput(images=views)
        if not ctx.has_images:
            raise BackendError(NO_IMAGES)
        images = [r.rgb for r in ctx.renders(viewpoint)]
        return replace(self.perceive_images(images, model_kinds, labels), images=views)

    def perceive_images(self, images: Sequence[np.ndarray], kinds: frozenset[str],
                        labels: Sequence[str]) -> ViewpointOutput:
        """The 36 views of one viewpoint as (H, W, 3) uint8 arrays, in view order."""
        for i, im in enumerate(images):
            shape = tuple(np.asarray(im).shape)
            if shape != (self.height, self.width, 3):
                raise ImageSizeError(f"view {i}: image is {shape}, the hf backend is configured "
                                     f"for {self.height}x{self.width}x3 (--image-size "
                                     f"{self.width}x{self.height})")
        from PIL import Image

        pil = [Image.fromarray(np.asarray(im, dtype=np.uint8)) for im in images]
        caps = feats = dets = masks = None
        blip_feats = FEATURES in kinds and self.feature_family is None
        if CAPTIONS in kinds or blip_feats:
            caps, feats = self._caption(pil, CAPTIONS in kinds, blip_feats)
        if FEATURES in kinds and self.feature_family is not None:
            feats = self._features(pil)
        if DETECTIONS in kinds:
            dets = self._detect_vocab(pil, sorted(set(labels)))
        if MASKS in kinds:
            masks = self._masks(pil)
        return ViewpointOutput(captions=caps, detections=dets, masks=masks, features=feats)

    def _batches(self, n: int) -> list[range]:
        return [range(s, min(n, s + self.batch_size)) for s in range(0, n, self.batch_size)]

    def _caption(self, pil: list[Any], want_caps: bool, want_feats: bool
                 ) -> tuple[list[str] | None, np.ndarray | None]:
        import torch

        proc, model = self._load("captioner")
        caps: list[str] = []
        feats: list[np.ndarray] = []
        for b in self._batches(len(pil)):
            pv = proc(images=[pil[i] for i in b], return_tensors="pt")["pixel_values"]
            pv = pv.to(self.device)
            with torch.no_grad():
                if want_caps:
                    ids = model.generate(pixel_values=pv, max_new_tokens=self.caption_max_tokens,
                                         do_sample=False, num_beams=1)
                    caps += [" ".join(t.split()) for t in
                             proc.batch_decode(ids, skip_special_tokens=True)]
                if want_feats:
                    f = model.vision_model(pixel_values=pv).pooler_output
                    feats.append(f.float().cpu().numpy())
        f_arr = np.round(np.concatenate(feats), 4).astype(np.float32) if want_feats else None
        return (caps if want_caps else None), f_arr

    def _features(self, pil: list[Any]) -> np.ndarray:
        """(36, D) float32 from the ViT/CLIP feature model, rounded to 4 decimals."""
        import torch

        proc, model = self._load("features")
        feats: list[np.ndarray] = []
        for b in self._batches(len(pil)):
            pv = proc(images=[pil[i] for i in b], return_tensors="pt")["pixel_values"]
            with torch.no_grad():
                out = model(pixel_values=pv.to(self.device))
            f = out.last_hidden_state[:, 0] if self.feature_family == "vit" else out.image_embeds
            feats.append(f.float().cpu().numpy())
        return np.round(np.concatenate(feats), 4).astype(np.float32)

    # Grounding-DINO ---------------------------------------------------------------------------
    def _prompt_chunks(self, labels: Sequence[str]) -> list[tuple[list[int], list[tuple[str, int,
                                                                                       int]]]]:
        """Pack labels into token-id prompts ``[CLS] l1 . l2 . ... [SEP]`` of at most
        ``max_text_len`` tokens; each with its labels' token spans [start, end)."""
        proc, model = self._load("detector")
        tok = proc.tokenizer
        max_len = int(getattr(model.config, "max_text_len", 256))
        dot = tok(".", add_special_tokens=False)["input_ids"]
        chunks: list[tuple[list[int], list[tuple[str, int, int]]]] = []
        ids: list[int] = [tok.cls_token_id]
        spans: list[tuple[str, int, int]] = []
        for lab in labels:
            lid = tok(lab, add_special_tokens=False)["input_ids"]
            if not lid:
                continue
            if 1 + len(lid) + len(dot) + 1 > max_len:
                lid = lid[:max_len - 2 - len(dot)]
            if len(ids) + len(lid) + len(dot) + 1 > max_len and spans:
                chunks.append((ids + [tok.sep_token_id], spans))
                ids, spans = [tok.cls_token_id], []
            spans.append((lab, len(ids), len(ids) + len(lid)))
            ids = ids + lid + dot
        if spans:
            chunks.append((ids + [tok.sep_token_id], spans))
        return chunks

    def _run_detector(self, pil: list[Any], ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(probs (N, Q, len(ids)), boxes (N, Q, 4) as normalised cx, cy, w, h)."""
        import torch

        proc, model = self._load("detector")
        probs, boxes = [], []
        for b in self._batches(len(pil)):
            enc = proc.image_processor(images=[pil[i] for i in b], return_tensors="pt")
            n = len(b)
            input_ids = torch.tensor([ids] * n, dtype=torch.long)
            with torch.no_grad():
                out = model(pixel_values=enc["pixel_values"].to(self.device),
                            pixel_mask=enc["pixel_mask"].to(self.device) if "pixel_mask" in enc
                            else None,
                            input_ids=input_ids.to(self.device),
                            attention_mask=torch.ones_like(input_ids).to(self.device),
                            token_type_ids=torch.zeros_like(input_ids).to(self.device))
            probs.append(torch.sigmoid(out.logits[:, :, :len(ids)]).float().cpu().numpy())
            boxes.append(out.pred_boxes.float().cpu().numpy())
        return np.concatenate(probs), np.concatenate(boxes)

    @staticmethod
    def _to_view_box(b: np.ndarray) -> tuple[float, float, float, float]:
        cx, cy, w, h = (float(x) for x in b)
        x0 = min(max((cx - w / 2) * VIEW_WIDTH, 0.0), VIEW_WIDTH)
        y0 = min(max((cy - h / 2) * VIEW_HEIGHT, 0.0), VIEW_HEIGHT)
        x1 = min(max((cx + w / 2) * VIEW_WIDTH, 0.0), VIEW_WIDTH)
        y1 = min(max((cy + h / 2) * VIEW_HEIGHT, 0.0), VIEW_HEIGHT)
        return (round(x0, 1), round(y0, 1), round(x1 - x0, 1), round(y1 - y0, 1))

    def _detect_vocab(self, pil: list[Any], labels: list[str]) -> list[Detection]:
        out: list[Detection] = []
        if not labels:
            return out
        for ids, spans in self._prompt_chunks(labels):
            probs, boxes = self._run_detector(pil, ids)
            content = [i for _, s, e in spans for i in range(s, e)]
            box_max = probs[:, :, content].max(axis=2)  # (N, Q)
            for lab, s, e in spans:
                lab_score = probs[:, :, s:e].max(axis=2)
                ok = (box_max >= self.th["det_box"]) & (lab_score >= self.th["det_text"])
                for v in range(len(pil)):
                    qs = np.flatnonzero(ok[v])
                    qs = qs[np.argsort(-lab_score[v, qs], kind="stable")][:self.max_per_label]
                    for q in qs:
                        box = self._to_view_box(boxes[v, q])
                        if box[2] < 1 or box[3] < 1:
                            continue
                        out.append(Detection(v, lab, round(float(lab_score[v, q]), 4), box))
        return out

    def _phrase_boxes(self, pil: list[Any], prompt: str, box_th: float, text_th: float
                      ) -> list[list[tuple[tuple[float, float, float, float], float]]]:
        proc, _ = self._load("detector")
        tok = proc.tokenizer
        text = prompt.strip().lower()
        text = text if text.endswith(".") else text + " ."
        ids = tok(text)["input_ids"]
        probs, boxes = self._run_detector(pil, ids)
        special = {tok.cls_token_id, tok.sep_token_id, tok.pad_token_id}
        content = [i for i, t in enumerate(ids) if t not in special]
        p = probs[:, :, content]
        box_max = p.max(axis=2)
        out = []
        for v in range(len(pil)):
            keep = np.flatnonzero((box_max[v] >= box_th) & (p[v].max(axis=1) >= text_th))
            keep = keep[np.argsort(-box_max[v, keep], kind="stable")]
            row = []
            for q in keep:
                b = self._to_view_box(boxes[v, q])
                if b[2] >= 1 and b[3] >= 1:
                    row.append((b, round(float(box_max[v, q]), 4)))
            out.append(row)
        return out

    def _segment(self, pil: list[Any], prompts: list[list[list[tuple[tuple[float, float, float,
                                                                        float], float]]]]
                 ) -> list[list[np.ndarray]]:
        """For each prompt's per-view boxes, the union of SAM's masks of each view's boxes at
        the image size. One image-encoder pass per batch of views serves every prompt; the
        boxes of a batch are padded to one count (padding masks are dropped)."""
        import torch

        proc, model = self._load("segmenter")
        sx, sy = self.width / VIEW_WIDTH, self.height / VIEW_HEIGHT
        out: list[list[np.ndarray]] = [[] for _ in prompts]
        for b in self._batches(len(pil)):
            images = [pil[i] for i in b]
            emb = None
            for p, boxes in enumerate(prompts):
                nmax = max(len(boxes[i]) for i in b)
                if nmax == 0:
                    out[p] += [np.zeros((self.height, self.width), bool) for _ in b]
                    continue
                padded = []
                for i in b:
                    xyxy = [[x * sx, y * sy, (x + w) * sx, (y + h) * sy]
                            for (x, y, w, h), _ in boxes[i]]
                    xyxy = xyxy or [[0.0, 0.0, float(self.width), float(self.height)]]
                    padded.append(xyxy + [xyxy[0]] * (nmax - len(xyxy)))
                enc = proc(images=images, input_boxes=padded, return_tensors="pt")
                with torch.no_grad():
                    if emb is None:
                        emb = model.get_image_embeddings(enc["pixel_values"].to(self.device))
                    res = model(image_embeddings=emb,
                                input_boxes=enc["input_boxes"].to(self.device),
                                multimask_output=False)
                masks = proc.image_processor.post_process_masks(
                    res.pred_masks.cpu(), enc["original_sizes"], enc["reshaped_input_sizes"])
                for j, i in enumerate(b):
                    m = np.asarray(masks[j].numpy()).reshape(-1, self.height, self.width)
                    union = np.asarray(m[:len(boxes[i])].any(axis=0), dtype=bool)
                    out[p].append(union if boxes[i]
                                  else np.zeros((self.height, self.width), bool))
        return out

    def _masks(self, pil: list[Any]) -> list[ViewMasks]:
        floor_boxes = self._phrase_boxes(pil, self.prompts["floor"], self.th["floor_box"],
                                         self.th["floor_text"])
        door_boxes = self._phrase_boxes(pil, self.prompts["door_frame"], self.th["door_box"],
                                        self.th["door_text"])
        floor, door = self._segment(pil, [floor_boxes, door_boxes])
        return [ViewMasks(v, self.height, self.width, tuple(rle.encode(floor[v])),
                          tuple(rle.encode(door[v])), tuple(b for b, _ in door_boxes[v]),
                          tuple(s for _, s in door_boxes[v])) for v in range(len(pil))]
