"""Text readers: the lines printed on a pack, for the text verifier (``roboeye.text``).

``rapidocr``: PP-OCRv6 small text detection (DB) and recognition (CTC) on onnxruntime, from the model
files inside the installed ``rapidocr`` package (Apache-2.0; https://github.com/RapidAI/RapidOCR,
models from PaddleOCR). No angle classifier. Nothing is downloaded: the files are given to rapidocr by
path, and their sha256 is recorded in ``config()`` and checked in ``from_config``.

The pipeline is rapidocr's own detector and recognizer, driven here for three reasons: the detector
is run at a bounded scale (the short side at ``det_side``, down as well as up), the ``max_lines``
lines kept are chosen by detection score before recognition (rapidocr 3.10 sorts its boxes without
their scores), and a view whose item has been located (a ``Region``) is read there alone: the
detector sees the item's bounding box at the whole view's scale, and only the lines on the item are
recognised.

Install (rapidocr declares opencv-python-headless, which must not sit beside our contrib build):
``pip install --no-deps rapidocr==3.10.0 && pip install 'roboeye[text]'``.
"""

from __future__ import annotations

import functools
import logging
import threading
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np

from roboeye.backends.base import check_options
from roboeye.errors import BundleError, CheckpointError, InvalidInputError, OptionError
from roboeye.files import sha256_file

DET_MODEL = "PP-OCRv6_det_small.onnx"
REC_MODEL = "PP-OCRv6_rec_small.onnx"
INSTALL = "pip install --no-deps rapidocr==3.10.0 && pip install 'roboeye[text]'"
MAX_SIDE = 2000  # the detector's long side at most (rapidocr's Global.max_side_len)
LINE_DY_PX = 10  # boxes whose tops differ by less (detector frame) are one line (rapidocr's rule)


@dataclass(frozen=True)
class TextLine:
    text: str
    box: np.ndarray  # (4, 2) float32 corners, (x, y) px of the image read


@dataclass(frozen=True)
class Region:
    """Where the item lies in a view: its (N, 2) outline, px, and how far outside it a line's centre
    may lie and still count as on the item."""

    outline: np.ndarray
    margin_px: float

    def holds(self, box: np.ndarray) -> bool:
        """Whether a (4, 2) box's centre lies inside the outline or within the margin of it."""
        polygon = np.ascontiguousarray(self.outline, np.float32).reshape(-1, 1, 2)
        centre = tuple(float(v) for v in box.mean(axis=0))
        return cv2.pointPolygonTest(polygon, centre, True) >= -self.margin_px

    def bounds(self, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1): the outline's bounding box grown by the margin, within an (H, W) image
        (empty when the outline lies outside it)."""
        low = np.floor(self.outline.min(axis=0) - self.margin_px)
        high = np.ceil(self.outline.max(axis=0) + self.margin_px)
        x0, y0 = (int(np.clip(v, 0, n)) for v, n in zip(low, (shape[1], shape[0]), strict=True))
        x1, y1 = (int(np.clip(v, 0, n)) for v, n in zip(high, (shape[1], shape[0]), strict=True))
        return x0, y0, max(x0, x1), max(y0, y1)


class TextReader(ABC):
    """Reads the text lines in an image. Images are RGB ``uint8`` arrays of shape (H, W, 3)."""

    backend_id: ClassVar[str]

    @classmethod
    @abstractmethod
    def option_names(cls) -> frozenset[str]:
        """The options a user may give (``--reader-option KEY=VALUE``); see ``from_options``."""

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> TextReader:
        """``from_config`` on user options, after refusing any unknown key."""
        return cls.from_config(check_options(cls.backend_id, cls.option_names(), options))

    @abstractmethod
    def read_lines(self, image: np.ndarray, region: Region | None = None) -> list[TextLine]:
        """The text lines read in one (H, W, 3) RGB uint8 image with where they are, in reading order
        (top to bottom, left to right); with ``region``, only the lines whose box it ``holds``."""

    def read(self, image: np.ndarray) -> list[str]:
        """The text of ``read_lines``."""
        return [line.text for line in self.read_lines(image)]

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """JSON-serialisable settings recorded in the bundle manifest (model sha256s included)."""

    @classmethod
    @abstractmethod
    def from_config(cls, config: dict[str, Any]) -> TextReader:
        """Build from options or a recorded ``config()``; BundleError when recorded model checksums
        differ from the installed files."""


@dataclass(frozen=True)
class RapidOcrConfig:
    # detector input short side, up- or down-scaled (then rounded to multiples of 32). 736, rapidocr's
    # default: on the Packages val photos 480 and 400 lost words (true item alone on top 37 and 30
    # times of 95 against 40, a sibling on top 16 and 15 against 11) for 0.57x and 0.47x of the CPU
    det_side: int = 736
    min_score: float = 0.5  # lines recognised with a lower confidence are dropped (rapidocr's text_score)
    # the most confidently detected lines recognised (bounds cost on a busy photo): a val photo has
    # up to 36 lines, and 24 changed no outcome there
    max_lines: int = 24
    # onnxruntime intra-op threads: on 2 shared cores 1 was faster than 2 in wall time (the second
    # thread waits for a core the services also use)
    threads: int = 1

    def __post_init__(self) -> None:
        if not 32 <= self.det_side <= MAX_SIDE:
            raise OptionError(f"rapidocr det_side must be in [32, {MAX_SIDE}], got {self.det_side}")
        if not 0.0 <= self.min_score <= 1.0:
            raise OptionError(f"rapidocr min_score must be in [0, 1], got {self.min_score}")
        if self.max_lines < 1 or self.threads < 1:
            raise OptionError(
                f"rapidocr max_lines ({self.max_lines}) and threads ({self.threads}) must be >= 1"
            )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> RapidOcrConfig:
        """From options (strings from the CLI are converted to each field's type)."""
        kinds = {f.name: f.type for f in fields(cls)}
        try:
            return cls(**{k: int(v) if kinds[k] == "int" else float(v) for k, v in values.items()})
        except (TypeError, ValueError) as exc:  # e.g. "abc", null or a list for a number
            raise OptionError(f"rapidocr options {values}: {exc}") from exc


# Recorded by ``config()`` only (not options).
_RECORD_ONLY = ("backend_id", "det_model", "det_model_sha256", "rec_model", "rec_model_sha256", "package")


def _rapidocr_root() -> Path:
    try:
        import rapidocr
        from rapidocr.utils.log import logger
    except ImportError as exc:
        raise CheckpointError(f"the rapidocr reader needs the rapidocr package: {INSTALL}") from exc
    logger.setLevel(logging.WARNING)  # not its INFO lines per model loaded
    return Path(rapidocr.__file__).parent


def package_models() -> dict[str, Path]:
    """det/rec -> path of the model file inside the installed ``rapidocr`` package."""
    models = _rapidocr_root() / "models"
    return {"det": models / DET_MODEL, "rec": models / REC_MODEL}


@functools.lru_cache(maxsize=8)
def _sha256(path: Path, size: int, mtime_ns: int) -> str:
    return sha256_file(path)


def model_sha256(path: Path) -> str:
    """sha256 of a model file, computed once per (path, size, mtime)."""
    if not path.is_file():
        raise BundleError(f"rapidocr model file not found: {path} ({INSTALL})")
    stat = path.stat()
    return _sha256(path, stat.st_size, stat.st_mtime_ns)


@dataclass(frozen=True)
class _Engine:
    """rapidocr's detector and recognizer on two onnxruntime sessions (shared by readers)."""

    detector: Any  # rapidocr.ch_ppocr_det.TextDetector: .session, .postprocess_op
    recognizer: Any  # rapidocr.ch_ppocr_rec.TextRecognizer
    rec_input: Any  # rapidocr.ch_ppocr_rec.TextRecInput
    crop: Any  # rapidocr.utils.process_img.get_rotate_crop_image


@functools.lru_cache(maxsize=4)
def _engine(det_path: Path, rec_path: Path, threads: int) -> _Engine:
    root = _rapidocr_root()
    from rapidocr.ch_ppocr_det import TextDetector
    from rapidocr.ch_ppocr_rec import TextRecInput, TextRecognizer
    from rapidocr.utils.parse_parameters import ParseParams
    from rapidocr.utils.process_img import get_rotate_crop_image

    cfg = ParseParams.load(root / "config.yaml")
    ort = cfg.EngineConfig.onnxruntime
    ort.intra_op_num_threads, ort.inter_op_num_threads = threads, 1
    for section, path in ((cfg.Det, det_path), (cfg.Rec, rec_path)):
        section.engine_cfg, section.model_path, section.model_root_dir = ort, str(path), None
    cfg.Rec.font_path = None
    return _Engine(TextDetector(cfg.Det), TextRecognizer(cfg.Rec), TextRecInput, get_rotate_crop_image)


def _reading_order(boxes: np.ndarray) -> np.ndarray:
    """Indices of (N, 4, 2) boxes top to bottom, then left to right within a line (rapidocr's rule)."""
    by_y = np.argsort(boxes[:, 0, 1], kind="stable")
    line = np.concatenate([[0], np.cumsum(np.diff(boxes[by_y, 0, 1]) >= LINE_DY_PX)])
    return by_y[np.lexsort((boxes[by_y, 0, 0], line))]


class RapidOcrReader(TextReader):
    """PP-OCRv6 small detection + recognition (see the module docstring).

    Construction is cheap after the first reader of the same models and ``threads`` in a process:
    the onnxruntime sessions are shared (about 1.5 s to build, ~100 MB). ``read`` holds a lock, so a
    reader used from several threads serialises rather than interleaves; give each worker process its
    own reader.
    """

    backend_id = "rapidocr"

    def __init__(self, config: RapidOcrConfig | None = None) -> None:
        self.cfg = config or RapidOcrConfig()
        self.models = package_models()
        self._sha = {name: model_sha256(path) for name, path in self.models.items()}
        self._engine = _engine(self.models["det"], self.models["rec"], self.cfg.threads)
        self._lock = threading.Lock()

    def _detector_input(self, bgr: np.ndarray, ratio: float) -> np.ndarray:
        """(1, 3, H', W') float32 in [-1, 1]: the image scaled by ``ratio``, each side rounded to a
        multiple of 32."""
        h, w = bgr.shape[:2]
        size = (max(32, round(w * ratio / 32) * 32), max(32, round(h * ratio / 32) * 32))  # (W', H')
        resized = cv2.resize(bgr, size).astype(np.float32)
        return ((resized / 127.5 - 1.0).transpose(2, 0, 1))[None]  # (1, 3, H', W')

    def read_lines(self, image: np.ndarray, region: Region | None = None) -> list[TextLine]:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InvalidInputError(f"expected an RGB uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
        bgr = np.ascontiguousarray(image[..., ::-1])  # rapidocr's models take OpenCV's BGR
        h, w = bgr.shape[:2]
        # the whole view's scale: the short side at det_side, the long at most MAX_SIDE
        ratio = min(self.cfg.det_side / min(h, w), MAX_SIDE / max(h, w))
        x0, y0, x1, y1 = (0, 0, w, h) if region is None else region.bounds((h, w))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return []
        window = bgr[y0:y1, x0:x1]
        engine = self._engine
        with self._lock:
            prediction = engine.detector.session(self._detector_input(window, ratio))
            boxes, scores = engine.detector.postprocess_op(prediction, window.shape[:2])  # window px
            boxes = np.asarray(boxes, np.float32).reshape(-1, 4, 2) + np.float32([x0, y0])
            scores = np.asarray(scores, np.float64).reshape(-1)
            if region is not None:
                held = np.array([region.holds(box) for box in boxes], bool)
                boxes, scores = boxes[held], scores[held]
            if len(boxes) == 0:
                return []
            keep = np.argsort(-scores, kind="stable")[: self.cfg.max_lines]
            boxes = boxes[keep][_reading_order(boxes[keep])]
            crops = [engine.crop(bgr, box.astype(np.float32)) for box in boxes]
            result = engine.recognizer(engine.rec_input(img=crops))
        return [
            TextLine(text.strip(), box.astype(np.float32))
            for text, score, box in zip(result.txts, result.scores, boxes, strict=True)
            if text.strip() and score >= self.cfg.min_score
        ]

    # -- manifest -----------------------------------------------------------------------------
    @classmethod
    def option_names(cls) -> frozenset[str]:
        return frozenset(f.name for f in fields(RapidOcrConfig))

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RapidOcrReader:
        """Build from options or from a bundle's recorded ``config()``.

        A recorded config carries the models' sha256: the installed files must match, so a catalog's
        words are never compared with reads of another model.
        """
        cfg = RapidOcrConfig.from_dict({k: v for k, v in config.items() if k not in _RECORD_ONLY})
        for name, path in package_models().items():
            recorded = config.get(f"{name}_model_sha256")
            if recorded is None:
                continue
            found = model_sha256(path)
            if found != recorded:
                raise BundleError(
                    f"rapidocr {name} model {path} has sha256 {found}, the bundle was built with {recorded}"
                )
        return cls(cfg)

    def config(self) -> dict[str, Any]:
        from importlib.metadata import version

        return {
            "backend_id": self.backend_id,
            **asdict(self.cfg),
            "det_model": self.models["det"].name,
            "det_model_sha256": self._sha["det"],
            "rec_model": self.models["rec"].name,
            "rec_model_sha256": self._sha["rec"],
            "package": f"rapidocr {version('rapidocr')}",
        }
