"""Pictures of pose predictions: masks, boxes and projected model points or 3D boxes.

Masks, 2D boxes and points are drawn with ``torchvision.utils`` (``draw_segmentation_masks``,
``draw_bounding_boxes``, ``draw_keypoints``) on a uint8 ``[3, H, W]`` image; the 3D-box edges,
the captions and the panel titles with PIL, whose lines take a colour and whose default font
takes a size. Every class has one colour (:func:`class_colour`), in every picture. Captions
are sized for the image and moved off each other (:func:`draw_poses`);
:func:`titled_panel` puts a title above a picture and :func:`side_by_side` joins panels.

Convention: poses map object to camera, ``x_cam = R x_obj + t`` (metres); pixels are
``(u, v) = (column, row)`` with integer centres; ``K`` projects camera points to pixels (see
:mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from torch import Tensor
from torchvision.utils import draw_bounding_boxes, draw_keypoints, draw_segmentation_masks

from .frame import FRAME_LAYOUT
from .geometry import check_intrinsics, project, transform_points

__all__ = [
    "BOX_EDGES",
    "class_colour",
    "caption_font_size",
    "box_corners",
    "intrinsics_from_frame",
    "frame_rgb",
    "draw_poses",
    "draw_frame_poses",
    "titled_panel",
    "side_by_side",
    "save_png",
    "legend_bar",
    "title_font_size",
]

#: The 12 edges of a box whose corners come from :func:`box_corners`.
BOX_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]

_PALETTE = [
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (220, 190, 255),
]  # fmt: skip


def class_colour(label: int) -> Tuple[int, int, int]:
    """The RGB colour of class ``label`` in every picture (12 distinct colours, then repeating)."""
    return _PALETTE[(int(label) - 1) % len(_PALETTE)]


def caption_font_size(height: int) -> int:
    """The caption font size (pixels) for an image ``height`` pixels high: 1/22 of it, 11 to 28."""
    return int(min(28, max(11, round(height / 22))))


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow < 10.1 or no FreeType: the fixed-size bitmap font
        return ImageFont.load_default()


def _to_pil(image: Tensor) -> Image.Image:
    return Image.fromarray(image.permute(1, 2, 0).contiguous().numpy())


def _from_pil(image: Image.Image) -> Tensor:
    return torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1).contiguous()


def _text_colour(background: Tuple[int, int, int]) -> Tuple[int, int, int]:
    luminance = 0.299 * background[0] + 0.587 * background[1] + 0.114 * background[2]
    return (0, 0, 0) if luminance > 140 else (255, 255, 255)


def _overlaps(a: Tuple[float, float, float, float], b: Tuple[float, float, float, float]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _overlap_area(a: Tuple[float, float, float, float], b: Tuple[float, float, float, float]) -> float:
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def _place_captions(
    boxes: Sequence[Sequence[float]], sizes: Sequence[Tuple[int, int]], width: int, height: int
) -> List[Tuple[float, float]]:
    """Top-left corners of captions, inside the image: above each box, else below it, else beside
    it, else further up or down its column; of these the first that covers no detection's box
    and no earlier caption, else the one covering the least box area (a caption hides a small
    object before any other), an earlier caption least of all."""
    placed: List[Tuple[float, float, float, float]] = []
    boxes = [tuple(float(c) for c in box) for box in boxes]
    corners = []
    for (x1, y1, x2, y2), (w, h) in zip(boxes, sizes):
        steps = range(1, max(1, height // max(h, 1)) + 1)
        candidates = [(x1, y1 - h), (x1, y2), (x2, y1), (x1 - w, y1)]
        candidates += [(x1, y) for k in steps for y in (y1 - h - k * h, y2 + k * h)]
        best, best_cost = None, None
        for x, y in candidates:
            x = float(min(max(x, 0), max(width - w, 0)))
            y = float(min(max(y, 0), max(height - h, 0)))
            rect = (x, y, x + w, y + h)
            cost = (
                sum(_overlaps(rect, other) for other in placed),
                sum(_overlap_area(rect, box) for box in boxes),
            )
            if best_cost is None or cost < best_cost:
                best, best_cost = rect, cost
            if cost == (0, 0.0):
                break
        placed.append(best)
        corners.append(best[:2])
    return corners


def box_corners(points: Tensor) -> Tensor:
    """The 8 corners of the axis-aligned box of object points, in the object frame.

    Args:
        points (Tensor): ``[P, 3]`` model points (metres).

    Returns:
        Tensor: ``[8, 3]``; corner ``i`` takes the max of axis ``k`` where bit ``k`` of ``i`` is
        set (``x`` is bit 2, ``y`` bit 1, ``z`` bit 0), matching :data:`BOX_EDGES`.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be a non-empty [P, 3] tensor, got shape {tuple(points.shape)}")
    lo, hi = points.amin(0), points.amax(0)
    bits = torch.tensor([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=torch.bool)
    return torch.where(bits, hi, lo)


def intrinsics_from_frame(frame: Tensor) -> Tensor:
    """Recover ``K`` from an ``encode_rgbd`` frame's own channels.

    Each measured pixel satisfies ``u = fx x/d + s y/d + cx`` and ``v = fy y/d + cy`` (the
    frame's x, y are the back-projection of its u, v, d), so a least-squares fit over the
    measured pixels gives ``K`` exactly, up to rounding.

    Args:
        frame (Tensor): ``[8, H, W]`` frame.

    Returns:
        Tensor: ``[3, 3]`` float64 intrinsics.

    Raises:
        ValueError: if fewer than 3 pixels have depth, or the fit is not a valid camera.
    """
    plain = frame.as_subclass(Tensor).detach().to("cpu", torch.float64)
    if plain.ndim != 3 or plain.shape[0] != FRAME_LAYOUT.num_channels:
        raise ValueError(f"expected an [8, H, W] encode_rgbd frame, got shape {tuple(plain.shape)}")
    L = FRAME_LAYOUT
    depth = plain[L.depth]
    valid = depth > 0
    if int(valid.sum()) < 3:
        raise ValueError("the frame has fewer than 3 pixels with depth: its intrinsics cannot be recovered")
    d = depth[valid]
    a, b = plain[L.xy.start][valid] / d, plain[L.xy.start + 1][valid] / d
    u, v = plain[L.uv.start][valid], plain[L.uv.start + 1][valid]
    ones = torch.ones_like(a)
    (fx, skew, cx) = torch.linalg.lstsq(torch.stack((a, b, ones), 1), u[:, None]).solution[:, 0].tolist()
    (fy, cy) = torch.linalg.lstsq(torch.stack((b, ones), 1), v[:, None]).solution[:, 0].tolist()
    K = torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return check_intrinsics(K)


def frame_rgb(frame: Tensor) -> Tensor:
    """The RGB channels of a frame as a uint8 ``[3, H, W]`` image."""
    rgb = frame.as_subclass(Tensor)[FRAME_LAYOUT.rgb].detach().cpu()
    return (rgb.clamp(0, 1) * 255).round().to(torch.uint8)


def draw_poses(
    image: Tensor,
    prediction: Mapping[str, Tensor],
    K: Tensor,
    *,
    object_points: Optional[Union[Tensor, Mapping[int, Tensor]]] = None,
    style: str = "box",
    class_names: Optional[Mapping[int, str]] = None,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
    mask_alpha: float = 0.4,
    max_points: int = 300,
    show_scores: bool = True,
) -> Tensor:
    """Draw each detection's mask, box, label and pose on an image.

    Args:
        image (Tensor): ``[3, H, W]`` uint8.
        prediction (dict): one image's model output: ``boxes [N, 4]``, ``labels [N]``,
            ``scores [N]``, optionally ``masks [N, 1, H, W]`` probabilities, and
            ``rotations [N, 3, 3]``, ``translations [N, 3]`` (metres).
        K (Tensor): ``[3, 3]`` intrinsics of ``image``.
        object_points (Tensor or dict, optional): model points per label (``[C, P, 3]`` indexed
            by label, or ``{label: [P, 3]}``), metres. Without them no pose is drawn.
        style (str): ``"box"`` draws the points' 3D bounding box, ``"points"`` the projected
            points themselves.
        class_names (dict[int, str], optional): label names for the captions.
        score_threshold (float): detections below this score are not drawn.
        mask_threshold (float): mask probability threshold.
        mask_alpha (float): mask opacity.
        max_points (int): at most this many points per object in ``"points"`` style.
        show_scores (bool): add each detection's score to its caption.

    Each caption is drawn in its class colour at :func:`caption_font_size`, above its box
    where that is free, else below it or further down, off the other captions wherever the
    image has room for it. 3D boxes
    are drawn in the class colour too, with lines ``H / 200`` pixels wide (at least 1).

    Returns:
        Tensor: ``[3, H, W]`` uint8, a new image.
    """
    if image.dtype != torch.uint8 or image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be a uint8 [3, H, W] tensor, got {image.dtype} {tuple(image.shape)}")
    if style not in ("box", "points"):
        raise ValueError(f"style must be 'box' or 'points', got {style!r}")
    K = check_intrinsics(torch.as_tensor(K, dtype=torch.float64))
    keep = prediction["scores"].detach().cpu() >= score_threshold
    labels = prediction["labels"].detach().cpu()[keep].tolist()
    scores = prediction["scores"].detach().cpu()[keep].tolist()
    colours = [class_colour(label) for label in labels]
    out = image.clone()
    if not labels:
        return _write_no_detections(out, score_threshold)
    if "masks" in prediction:
        masks = prediction["masks"].detach().cpu()[keep]
        masks = (masks[:, 0] if masks.ndim == 4 else masks) >= mask_threshold
        out = draw_segmentation_masks(out, masks, alpha=mask_alpha, colors=colours)
    boxes = prediction["boxes"].detach().cpu()[keep]
    out = draw_bounding_boxes(out, boxes, colors=colours, width=1)
    line_width = max(1, round(image.shape[-2] / 200))
    box_edges = []  # (pixels, colour) of each 3D box, drawn with PIL below
    if object_points is not None and "rotations" in prediction:
        rotations = prediction["rotations"].detach().cpu().to(torch.float64)[keep]
        translations = prediction["translations"].detach().cpu().to(torch.float64)[keep]
        for label, R, t, colour in zip(labels, rotations, translations, colours):
            points = _points_of(object_points, label)
            if points is None:
                continue
            if style == "box":
                points = box_corners(points)
            else:
                points = points[:: max(1, points.shape[0] // max_points)]
            camera = transform_points(R, t, points)
            in_front = camera[:, 2] > 1e-6
            if style == "box" and not bool(in_front.all()):
                continue  # a box crossing the camera plane cannot be drawn as a projection
            pixels = project(camera[in_front], K).to(torch.float32)
            out = draw_keypoints(out, pixels[None], colors=colour, radius=1)  # the points, or the box's corners
            if style == "box":
                box_edges.append((pixels.tolist(), colour))
    font = _font(caption_font_size(image.shape[-2]))
    canvas = _to_pil(out)
    draw = ImageDraw.Draw(canvas)
    for pixels, colour in box_edges:
        for i, j in BOX_EDGES:
            draw.line((tuple(pixels[i]), tuple(pixels[j])), fill=colour, width=line_width)
    captions = [str((class_names or {}).get(label, label)) + (f" {score:.2f}" if show_scores else "")
                for label, score in zip(labels, scores)]  # fmt: skip
    extents = [draw.textbbox((0, 0), text, font=font) for text in captions]
    sizes = [(right + 4, bottom + 3) for _, _, right, bottom in extents]
    corners = _place_captions(boxes.tolist(), sizes, image.shape[-1], image.shape[-2])
    for text, (x, y), (w, h), colour in zip(captions, corners, sizes, colours):
        draw.rectangle((x, y, x + w - 1, y + h - 1), fill=colour)
        draw.text((x + 2, y + 1), text, fill=_text_colour(colour), font=font)
    return _from_pil(canvas)


def _write_no_detections(image: Tensor, score_threshold: float) -> Tensor:
    """``image`` with "no detections" written across its middle, on a dark band."""
    font = _font(round(1.25 * caption_font_size(image.shape[-2])))
    canvas = _to_pil(image)
    draw = ImageDraw.Draw(canvas)
    text = f"no detections (score >= {score_threshold:g})"
    _, _, w, h = draw.textbbox((0, 0), text, font=font)
    x, y = max(0, (image.shape[-1] - w) // 2), max(0, (image.shape[-2] - h) // 2)
    draw.rectangle((x - 4, y - 3, x + w + 4, y + h + 5), fill=(32, 32, 32))
    draw.text((x, y), text, fill=(255, 255, 255), font=font)
    return _from_pil(canvas)


def legend_bar(image: Tensor, labels: Sequence[int], *, class_names: Optional[Mapping[int, str]] = None) -> Tensor:
    """``image`` with a white bar below it: a swatch of each class colour and the class's name.

    Args:
        image (Tensor): ``[3, H, W]`` uint8.
        labels (sequence of int): the classes to list, in order (each once).
        class_names (dict[int, str], optional): their names; default the label number.

    Returns:
        Tensor: ``[3, H + bar, W]`` uint8; ``image`` itself when ``labels`` is empty.
    """
    if image.dtype != torch.uint8 or image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be a uint8 [3, H, W] tensor, got {image.dtype} {tuple(image.shape)}")
    labels = list(dict.fromkeys(int(label) for label in labels))
    if not labels:
        return image
    font = _font(caption_font_size(image.shape[-2]))
    line = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), "Ag", font=font)[3] + 6
    entries, x, y, width = [], 6, 4, image.shape[-1]
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    for label in labels:
        text = str((class_names or {}).get(label, label))
        extent = line + measure.textbbox((0, 0), text, font=font)[2] + 12  # swatch, gap, text, gap
        if x > 6 and x + extent > width:  # wrap onto a new line
            x, y = 6, y + line
        entries.append((label, text, x, y))
        x += extent
    bar = Image.new("RGB", (width, y + line + 4), (255, 255, 255))
    draw = ImageDraw.Draw(bar)
    for label, text, x, y in entries:
        draw.rectangle((x, y + 2, x + line - 6, y + line - 4), fill=class_colour(label), outline=(0, 0, 0))
        draw.text((x + line, y + 1), text, fill=(0, 0, 0), font=font)
    return torch.cat([image, _from_pil(bar)], dim=1)


def title_font_size(title: str, width: int, *, largest: int) -> int:
    """The largest font size up to ``largest`` (at least 8) at which ``title`` fits ``width`` pixels."""
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    size = largest
    while size > 8 and measure.textbbox((0, 0), title, font=_font(size))[2] + 12 > width:
        size -= 1
    return size


def titled_panel(image: Tensor, title: str, *, font_size: Optional[int] = None) -> Tensor:
    """``image`` with a dark bar above it holding ``title`` in white.

    Args:
        image (Tensor): ``[3, H, W]`` uint8.
        title (str): the panel's name, e.g. ``"ground truth"`` or ``"Uni6D (rt)"``.
        font_size (int, optional): default :func:`caption_font_size` of ``H`` plus a quarter.

    Returns:
        Tensor: ``[3, H + bar, W]`` uint8.
    """
    if image.dtype != torch.uint8 or image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be a uint8 [3, H, W] tensor, got {image.dtype} {tuple(image.shape)}")
    font = _font(font_size or round(1.25 * caption_font_size(image.shape[-2])))
    # the same height whatever the title's letters, so panels in a row line up
    bar_height = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), "Ag", font=font)[3] + 8
    bar = Image.new("RGB", (image.shape[-1], bar_height), (32, 32, 32))
    ImageDraw.Draw(bar).text((6, 4), title, fill=(255, 255, 255), font=font)
    return torch.cat([_from_pil(bar), image], dim=1)


def side_by_side(panels: Sequence[Tensor], *, gap: int = 4) -> Tensor:
    """Panels (``[3, H_i, W_i]`` uint8) in a row, top-aligned, ``gap`` white pixels apart; shorter
    panels are padded white at the bottom."""
    if not panels:
        raise ValueError("side_by_side needs at least one panel")
    height = max(p.shape[-2] for p in panels)
    row = []
    for index, panel in enumerate(panels):
        if index:
            row.append(torch.full((3, height, gap), 255, dtype=torch.uint8))
        pad = torch.full((3, height - panel.shape[-2], panel.shape[-1]), 255, dtype=torch.uint8)
        row.append(torch.cat([panel, pad], dim=1))
    return torch.cat(row, dim=2)


def _points_of(object_points: Union[Tensor, Mapping[int, Tensor]], label: int) -> Optional[Tensor]:
    if isinstance(object_points, Mapping):
        points = object_points.get(label)
    elif 0 < label < object_points.shape[0]:
        points = object_points[label]
    else:
        points = None
    if points is None:
        return None
    points = torch.as_tensor(points).detach().cpu().to(torch.float64)
    return points if points.abs().sum() > 0 else None  # an all-zero row is a class without points


def save_png(image: Tensor, path: Union[str, Path]) -> Path:
    """Write a uint8 ``[3, H, W]`` RGB image as PNG (through a temporary file renamed into place)."""
    import cv2

    path = Path(path)
    ok, encoded = cv2.imencode(".png", image.permute(1, 2, 0).flip(-1).contiguous().numpy())
    if not ok:
        raise ValueError(f"OpenCV could not encode a {tuple(image.shape)} image as PNG")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(encoded.tobytes())
    tmp.replace(path)
    return path


def draw_frame_poses(
    frame: Tensor,
    prediction: Mapping[str, Tensor],
    *,
    K: Optional[Tensor] = None,
    **kwargs,
) -> Tensor:
    """:func:`draw_poses` on a frame's own RGB, with ``K`` recovered from the frame if not given."""
    return draw_poses(frame_rgb(frame), prediction, K if K is not None else intrinsics_from_frame(frame), **kwargs)
