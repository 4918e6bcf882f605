"""Tests of the McGurk experiment; helpers shared by them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hierface.io.files import write_json
from hierface.mcgurk.tuples import parse_tuples

SMALL_TUPLES = """
format = "hierface-mcgurk-tuples"
version = 1

[[example]]
id = "ex1"
audio = "might"
video = "die"
mcgurk = "night"

[[example]]
id = "ex2"
audio = "boat"
video = "goat"
mcgurk = "dote"

[[tuple]]
audio = "bat"
video = "vet"
mcgurk = "vat"
[tuple.any]
audio = ["bat"]
mcgurk = ["vat", "fat"]
[tuple.expected]
audio = ["bat"]
mcgurk = ["vat", "fat"]

[[tuple]]
audio = "mat"
video = "dead"
mcgurk = "gnat"
[tuple.any]
audio = ["mat"]
mcgurk = ["gnat", "nat", "knat"]
[tuple.expected]
audio = ["mat"]
mcgurk = ["gnat", "nat", "knat"]

[[tuple]]
audio = "mock"
video = "dock"
mcgurk = "knock"
[tuple.any]
audio = ["mock", "muck"]
mcgurk = ["knock", "nock", "hock"]
[tuple.expected]
audio = ["mock"]
mcgurk = ["knock", "nock"]
other = ["muck", "hock"]
"""


def small_tuples():
    return parse_tuples(SMALL_TUPLES, path="small.toml")


def make_fake_stimdir(root: Path, *, sizes=((64, 48), (128, 96)), duration_s: float = 0.4) -> tuple[Path, object]:
    """A stimulus folder in the manifest format, with tiny real MP4s (a coloured square and a tone)."""
    from hierface.io.encode import VideoWriter

    tuples = small_tuples()
    root.mkdir(parents=True, exist_ok=True)
    fps, sr = 25, 44100
    n = int(round(duration_s * fps))
    t = np.arange(int(round(duration_s * sr))) / sr
    audio = (0.2 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)

    def clip(rel: str, size, colour) -> None:
        w, h = size
        frames = np.zeros((n, h, w, 3), np.uint8)
        frames[:] = colour
        for i in range(n):
            frames[i, : h // 2, (i * 3) % w] = 255
        with VideoWriter(root / rel, fps=fps, size=size, audio=audio, audio_rate=sr, preset="ultrafast") as vw:
            for f in frames:
                vw.write(f)

    entries, examples = [], []
    for k, tp in enumerate(tuples.tuples):
        for typ in ("real", "synthetic"):
            for size in sizes:
                lab = f"{size[0]}x{size[1]}"
                rel = f"stimuli/{typ}/{tp.id}_{lab}.mp4"
                clip(rel, size, (40 * k, 120 if typ == "real" else 30, 90))
                entries.append({"id": f"{tp.id}.{typ}.{lab}", "tuple_id": tp.id,
                                "tuple": {"audio": tp.audio, "video": tp.video, "mcgurk": tp.mcgurk}, "type": typ,
                                "size": lab, "width": size[0], "height": size[1], "file": rel,
                                "duration_s": duration_s})
    for e in tuples.examples:
        rel = f"examples/real/{e.id}.mp4"
        clip(rel, sizes[-1], (200, 200, 200))
        examples.append({"id": f"{e.id}.real.x", "tuple_id": e.id,
                         "tuple": {"audio": e.audio, "video": e.video, "mcgurk": e.mcgurk}, "type": "real",
                         "size": "x", "width": sizes[-1][0], "height": sizes[-1][1], "file": rel,
                         "duration_s": duration_s})
    write_json(root / "manifest.json", {"format": "hierface-mcgurk-stimuli", "version": 1, "tuples_file": "small.toml",
                                        "stimuli": entries, "examples": examples})
    return root, tuples
