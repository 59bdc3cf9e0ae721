"""``leafpipe bench look``: how the set reads in a rendered frame, from its EXR alone.

For each object of the frame's ``CryptoObject`` manifest (the ground, the trunks, the assets'
bark ``<emitter>_bark``, the set pieces, the backdrop), the pixels it covers (matte at least
:data:`COVER`, decoded by :func:`leafpipe.render.outputs.cryptomatte.matte`): how many, the
fraction whose beauty is exactly 0 in all three channels (a black, unlit surface: back faces of a
one-sided material), and their mean luminance (the linear beauty's Y in the EXR's own space).
``bark_to_ground`` is the bark's mean luminance (every ``*_bark`` and ``*_trunk`` pixel) over the
ground's: at least 1/10 for bark a lighter would keep.
"""

from __future__ import annotations

import json

import numpy as np

#: A pixel belongs to an object when its matte covers at least this much of it.
COVER = 0.9
#: Luminance (Y) rows of the EXR spaces: AP1 (ACEScg, from its RGB-to-XYZ matrix) and Rec.709.
Y_ROWS = {"acescg": (0.2722287, 0.6740818, 0.0536895), "rec709": (0.2126, 0.7152, 0.0722)}


def object_figures(path) -> dict:
    """The figures of the module docstring for one EXR frame."""
    from leafpipe.render.outputs.cryptomatte import matte
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.outputs.preview import space_of

    channels, header = read_exr(path)
    rgb = np.stack([np.asarray(channels[c], np.float64) for c in "RGB"], axis=-1)
    y = rgb @ np.asarray(Y_ROWS[space_of(header)])
    black = np.all(rgb == 0.0, axis=-1)
    key = next(k.split("/")[1] for k, v in header.items() if k.endswith("/name") and v == "CryptoObject")
    names = sorted(json.loads(header[f"cryptomatte/{key}/manifest"]))
    crypto = {c: v for c, v in channels.items() if c.startswith("CryptoObject")}
    objects, bark, ground = {}, np.zeros(y.shape, bool), np.zeros(y.shape, bool)
    for name in names:
        on = matte(crypto, name, "CryptoObject") >= COVER
        if not on.any():
            continue
        objects[name] = {"pixels": int(on.sum()), "black_fraction": float(black[on].mean()),
                         "mean_luminance": float(y[on].mean())}
        bark |= on if name.endswith(("_bark", "_trunk")) else False
        ground |= on if name == "ground" else False
    out = {"frame": str(path), "objects": objects}
    if bark.any():
        out["bark"] = {"pixels": int(bark.sum()), "black_fraction": float(black[bark].mean()),
                       "mean_luminance": float(y[bark].mean())}
    if bark.any() and ground.any():
        out["bark_to_ground"] = float(y[bark].mean() / max(y[ground].mean(), 1e-30))
    return out


def format_figures(report: dict) -> str:
    lines = [f"frame: {report['frame']}"]
    for name, o in report["objects"].items():
        lines.append(f"{name}: {o['pixels']} px, {100 * o['black_fraction']:.2f} % exactly 0, "
                     f"mean Y {o['mean_luminance']:.4g}")
    if "bark" in report:
        b = report["bark"]
        lines.append(f"bark: {b['pixels']} px, {100 * b['black_fraction']:.2f} % exactly 0, "
                     f"mean Y {b['mean_luminance']:.4g}")
    if "bark_to_ground" in report:
        lines.append(f"bark_to_ground: {report['bark_to_ground']:.3f}")
    return "\n".join(lines)
