"""The demo catalog: seeded synthetic warehouse items, their reference views and labelled query views.

Each item is a box with a printed front and side (colour band, brand text,
pattern, barcode). Items come in look-alike families of two that share colours
and pattern but differ in text and logo, so a global descriptor confuses them
and keypoint verification tells them apart. Queries add what a robot cell
sees: perspective change, rotation, scale, cluttered tote, partial occlusion,
lighting change, blur and JPEG artefacts. ``unknown_items`` more items are drawn
the same way but left out of the catalog (new SKUs not yet indexed): the first
half of them get training queries only, the rest test queries only, so the
calibrator learns from some and the test sees others it never saw.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from indexer.csv_files import write_csv
from roboeye.images import encode_image

FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
]


@dataclass(frozen=True)
class DemoConfig:
    items: int = 40
    reference_views: int = 3
    train_queries_per_item: int = 3
    test_queries_per_item: int = 2
    size: int = 320  # square output images
    seed: int = 0
    unknown_items: int = 0  # items with queries but no catalog references


def _colour(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def _word(rng: np.random.Generator, length: int) -> str:
    return "".join(rng.choice(list(string.ascii_uppercase), length))


def _face(rng: np.random.Generator, family: np.random.Generator, width: int, height: int) -> np.ndarray:
    """One printed box face: ``family`` draws what look-alikes share, ``rng`` what makes the item unique."""
    base, band, ink = _colour(family), _colour(family), _colour(family)
    face = np.full((height, width, 3), base, np.uint8)
    pattern = int(family.integers(3))
    for _ in range(int(family.integers(6, 12))):
        centre = (int(family.integers(width)), int(family.integers(height)))
        if pattern == 0:
            cv2.circle(face, centre, int(family.integers(8, 30)), _colour(family), -1)
        elif pattern == 1:
            cv2.line(
                face, (0, centre[1]), (width, centre[1] + int(family.integers(-40, 40))), _colour(family), 6
            )
        else:
            size = int(family.integers(10, 40))
            cv2.rectangle(face, centre, (centre[0] + size, centre[1] + size), _colour(family), -1)
    cv2.rectangle(face, (0, height // 3), (width, height // 3 + height // 5), band, -1)
    cv2.putText(face, _word(rng, 5), (8, height // 3 + height // 7), FONTS[int(rng.integers(4))], 1.3, ink, 3)
    cv2.putText(face, _word(rng, 8), (10, height - 60), FONTS[int(rng.integers(4))], 0.8, (20, 20, 20), 2)
    logo_centre = (int(rng.integers(40, width - 40)), int(rng.integers(20, height // 3 - 10)))
    points = rng.integers(-28, 28, (5, 2)) + np.array(logo_centre)
    cv2.fillPoly(face, [points.astype(np.int32)], _colour(rng))
    bars = rng.integers(0, 2, 40)
    for i, bar in enumerate(bars):  # a barcode: unique per item, rich in corners
        if bar:
            cv2.rectangle(face, (10 + 4 * i, height - 40), (12 + 4 * i, height - 10), (0, 0, 0), -1)
    return face


@dataclass
class DemoItem:
    item_id: str
    front: np.ndarray  # (H, W, 3)
    side: np.ndarray


def make_items(config: DemoConfig) -> list[DemoItem]:
    rng = np.random.default_rng(config.seed)
    items = []
    for index in range(config.items + config.unknown_items):
        family_seed = config.seed * 100_003 + index // 2  # look-alike pairs
        front = _face(rng, np.random.default_rng(family_seed), 240, 300)
        side = _face(rng, np.random.default_rng(family_seed + 50_000), 120, 300)
        items.append(DemoItem(f"SKU-{index:04d}", front, side))
    return items


def _background(rng: np.random.Generator, size: int, clutter: bool, items: list[DemoItem]) -> np.ndarray:
    canvas = np.full((size, size, 3), rng.integers(90, 170), np.uint8)
    canvas = cv2.add(canvas, rng.integers(0, 25, (size, size, 3), dtype=np.uint8))
    if clutter:  # other packages and debris in the tote
        for _ in range(int(rng.integers(2, 5))):
            other = items[int(rng.integers(len(items)))].front
            patch = cv2.resize(other, (int(rng.integers(60, 140)), int(rng.integers(60, 140))))
            y = int(rng.integers(0, size - patch.shape[0]))
            x = int(rng.integers(0, size - patch.shape[1]))
            canvas[y : y + patch.shape[0], x : x + patch.shape[1]] = patch
        for _ in range(8):
            cv2.line(
                canvas,
                tuple(int(v) for v in rng.integers(0, size, 2)),
                tuple(int(v) for v in rng.integers(0, size, 2)),
                _colour(rng),
                int(rng.integers(2, 6)),
            )
    return canvas


def render_view(
    item: DemoItem, rng: np.random.Generator, size: int, query: bool, items: list[DemoItem]
) -> np.ndarray:
    """Render the box as two warped faces; query views add the robot cell's nuisances."""
    canvas = _background(rng, size, clutter=query, items=items)
    yaw = rng.uniform(-0.35, 0.35) if query else rng.uniform(-0.2, 0.2)
    scale = rng.uniform(0.55, 0.8) if query else 0.7
    angle = rng.uniform(-35, 35) if query else 0.0
    front_w, side_w, height = (
        size * scale * 0.62 * np.cos(yaw),
        size * scale * 0.35 * abs(np.sin(yaw)),
        size * scale,
    )
    x0 = (size - front_w - side_w) / 2 + (rng.uniform(-25, 25) if query else 0)
    y0 = (size - height) / 2 + (rng.uniform(-25, 25) if query else 0)
    skew = height * 0.08 * yaw
    front_quad = np.float32(
        [[x0, y0 - skew], [x0 + front_w, y0], [x0 + front_w, y0 + height], [x0, y0 + height + skew]]
    )
    side_quad = np.float32(
        [
            [x0 + front_w, y0],
            [x0 + front_w + side_w, y0 + skew],
            [x0 + front_w + side_w, y0 + height - skew],
            [x0 + front_w, y0 + height],
        ]
    )
    if yaw < 0:  # the side shows on the left
        front_quad[:, 0] += side_w
        side_quad[:, 0] -= front_w + side_w
    for face, quad, gain in ((item.front, front_quad, 1.0), (item.side, side_quad, 0.75)):
        h, w = face.shape[:2]
        matrix = cv2.getPerspectiveTransform(np.float32([[0, 0], [w, 0], [w, h], [0, h]]), quad)
        warped = cv2.warpPerspective((face * gain).astype(np.uint8), matrix, (size, size))
        mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), matrix, (size, size))
        canvas[mask > 0] = warped[mask > 0]
    if query:
        rotation = cv2.getRotationMatrix2D((size / 2, size / 2), angle, 1.0)
        canvas = cv2.warpAffine(canvas, rotation, (size, size), borderMode=cv2.BORDER_REFLECT)
        if rng.random() < 0.6:  # a gripper or another item in front
            w, h = (int(v) for v in rng.integers(40, 110, 2))
            x, y = (int(v) for v in rng.integers(0, size - 110, 2))
            cv2.rectangle(canvas, (x, y), (x + w, y + h), _colour(rng), -1)
        gain = rng.uniform(0.6, 1.4)
        gradient = np.linspace(rng.uniform(0.7, 1.0), rng.uniform(1.0, 1.3), size)[None, :, None]
        canvas = np.clip(canvas * gain * gradient, 0, 255).astype(np.uint8)
        if rng.random() < 0.5:
            k = int(rng.choice([3, 5]))
            canvas = cv2.GaussianBlur(canvas, (k, k), 0)
    return canvas


def generate_demo(out: Path, config: DemoConfig | None = None) -> dict[str, int]:
    """Write ``catalog.csv``, ``queries_train.csv``, ``queries_test.csv`` and their images under ``out``
    (and ``unknown_items.csv``, item_id,split, with ``unknown_items``)."""
    config = config or DemoConfig()
    rng = np.random.default_rng(config.seed + 1)
    every = make_items(config)
    items = every[: config.items]  # what the catalog holds, and the clutter in the totes
    (out / "catalog").mkdir(parents=True, exist_ok=True)
    (out / "queries").mkdir(parents=True, exist_ok=True)
    catalog_rows, query_rows = [], {"train": [], "test": []}
    counts = {"train": config.train_queries_per_item, "test": config.test_queries_per_item}

    def add_queries(item: DemoItem, split: str) -> None:
        for q in range(counts[split]):
            query_id = f"{split}-{item.item_id}-{q}"
            name = f"queries/{query_id}.jpg"
            image = render_view(item, rng, config.size, True, items)
            (out / name).write_bytes(encode_image(image, "JPEG", quality=int(rng.integers(35, 85))))
            query_rows[split].append([query_id, item.item_id, name])

    for item in items:
        for view in range(config.reference_views):
            name = f"catalog/{item.item_id}_{view}.png"
            (out / name).write_bytes(encode_image(render_view(item, rng, config.size, False, items), "PNG"))
            catalog_rows.append([item.item_id, name])
        add_queries(item, "train")
        add_queries(item, "test")
    unknown = every[config.items :]
    unknown_rows = [
        [item.item_id, "train" if n < len(unknown) // 2 else "test"] for n, item in enumerate(unknown)
    ]
    for item, (_, split) in zip(unknown, unknown_rows, strict=True):
        add_queries(item, split)
    if unknown:
        write_csv(out / "unknown_items.csv", ["item_id", "split"], unknown_rows)
    write_csv(out / "catalog.csv", ["item_id", "image"], catalog_rows)
    for split, rows in query_rows.items():
        write_csv(out / f"queries_{split}.csv", ["query_id", "item_id", "image"], rows)
    return {
        "items": len(items),
        "references": len(catalog_rows),
        **{k: len(v) for k, v in query_rows.items()},
        **({"unknown_items": len(unknown)} if unknown else {}),
    }
