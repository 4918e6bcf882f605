"""A recorded speaker on disk: the corpus directory and its lazy reader.

Layout of a corpus directory::

    manifest.json       format, version, sources (path, sha1, size), fps, frame size,
                        audio rate, counts, landmark scheme and landmarker settings
    landmarks.npz       landmarks (F, 68, 2) float32 (NaN where no face),
                        confidence (F,), no_face (F,) bool, n_faces (F,) int16,
                        detected (F,) bool, box (F, 4) float32
    observations.json   one entry per observation: frame and sample ranges,
                        transcript and word alignment
    audio.flac          mono audio of all sources, concatenated, native rate
    frames.npy          only with ``--store-frames``: (F, H, W, 3) uint8
    work/               checkpoints of an unfinished build (removed when done)

Frames are *not* stored by default: the corpus references its source videos
by path and SHA-1 and decodes frames on demand, so a 9-minute corpus takes a
few tens of megabytes. Global frame ``i`` is frame ``i - frame_offset`` of the
source that holds it; sources are concatenated in the order given.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from hierface.corpus.alignment import AlignedWord
from hierface.errors import CorpusError, InputFileError
from hierface.io import media
from hierface.io.files import check_array, read_json, read_npz

FORMAT_NAME = "hierface-corpus"
FORMAT_VERSION = 1
LANDMARK_ARRAYS = ("landmarks", "confidence", "no_face", "n_faces", "detected", "box")


@dataclass(frozen=True)
class Source:
    """One input video of a corpus."""

    path: str
    sha1: str
    size_bytes: int
    n_frames: int
    frame_offset: int
    n_audio_samples: int
    sample_offset: int

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Observation:
    """A sentence (by default one input clip): global frame and sample ranges and its words.

    Word times are seconds from the start of the observation.
    """

    name: str
    source: int
    frame_start: int
    frame_stop: int
    sample_start: int
    sample_stop: int
    transcript: str = ""
    words: tuple[AlignedWord, ...] = field(default_factory=tuple)

    @property
    def n_frames(self) -> int:
        return self.frame_stop - self.frame_start

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "source": self.source,
            "frame_start": self.frame_start,
            "frame_stop": self.frame_stop,
            "sample_start": self.sample_start,
            "sample_stop": self.sample_stop,
            "transcript": self.transcript,
            "words": [w.to_dict() for w in self.words],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Observation":
        return cls(
            name=d["name"], source=int(d["source"]), frame_start=int(d["frame_start"]),
            frame_stop=int(d["frame_stop"]), sample_start=int(d["sample_start"]),
            sample_stop=int(d["sample_stop"]), transcript=d.get("transcript", ""),
            words=tuple(AlignedWord(w["word"], float(w["start_s"]), float(w["end_s"])) for w in d.get("words", [])),
        )


class Corpus:
    """Read access to a corpus directory; everything heavy is loaded on first use."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not self.root.is_dir():
            raise CorpusError(f"{self.root}: no such corpus directory")
        if not manifest_path.exists():
            if (self.root / "work").exists():
                raise CorpusError(f"{self.root}: corpus build not finished; run `hierface corpus build` again to resume it")
            raise CorpusError(f"{self.root}: not a corpus (no manifest.json); build one with `hierface corpus build`")
        try:
            self.manifest = read_json(manifest_path)
        except InputFileError as exc:
            raise CorpusError(str(exc)) from None
        if self.manifest.get("format") != FORMAT_NAME:
            raise CorpusError(f"{manifest_path}: format is {self.manifest.get('format')!r}, expected {FORMAT_NAME!r}")
        if self.manifest.get("version") != FORMAT_VERSION:
            raise CorpusError(
                f"{manifest_path}: corpus format version {self.manifest.get('version')} is not supported "
                f"(this hierface reads version {FORMAT_VERSION}); rebuild the corpus"
            )
        self.sources = [Source(**s) for s in self.manifest["sources"]]
        self._offsets = np.array([s.frame_offset for s in self.sources] + [self.n_frames])

    # -- facts -------------------------------------------------------------
    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def n_frames(self) -> int:
        return int(self.manifest["n_frames"])

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        w, h = self.manifest["frame_size"]
        return int(w), int(h)

    @property
    def audio_sample_rate(self) -> int:
        return int(self.manifest["audio_sample_rate"])

    @property
    def landmark_scheme(self) -> str:
        return str(self.manifest["landmark_scheme"])

    # -- landmarks ----------------------------------------------------------
    @cached_property
    def _landmark_arrays(self) -> dict[str, np.ndarray]:
        path = self.root / "landmarks.npz"
        try:
            arrays = read_npz(path)
        except InputFileError as exc:
            raise CorpusError(str(exc)) from None
        n = self.n_frames
        shapes = {"landmarks": (n, 68, 2), "confidence": (n,), "no_face": (n,), "n_faces": (n,),
                  "detected": (n,), "box": (n, 4)}
        if "unusable" in arrays:
            shapes["unusable"] = (n,)
        for name, shape in shapes.items():
            if name not in arrays:
                raise CorpusError(f"{path}: array {name!r} is missing")
            try:
                check_array(name, arrays[name], shape, source=str(path))
            except InputFileError as exc:
                raise CorpusError(str(exc)) from None
        return arrays

    def landmark_arrays(self) -> dict[str, np.ndarray]:
        """Every per-frame landmark array (:data:`LANDMARK_ARRAYS`) by name."""
        return {k: self._landmark_arrays[k] for k in LANDMARK_ARRAYS}

    @property
    def landmarks(self) -> np.ndarray:
        """(F, 68, 2) float32 pixel (x, y); NaN on frames without a face."""
        return self._landmark_arrays["landmarks"]

    @property
    def confidence(self) -> np.ndarray:
        return self._landmark_arrays["confidence"]

    @property
    def no_face(self) -> np.ndarray:
        return self._landmark_arrays["no_face"]

    @property
    def unusable(self) -> np.ndarray:
        """(F,) int8 codes of :data:`hierface.corpus.quality.REASONS`: 0 for a frame the face model can learn
        from (corpora built before these flags: derived from ``no_face``)."""
        arrays = self._landmark_arrays
        if "unusable" in arrays:
            return arrays["unusable"]
        return np.asarray(self.no_face, dtype=np.int8)

    @property
    def n_faces(self) -> np.ndarray:
        """Faces the detector saw on each frame it ran on; -1 on tracked frames."""
        return self._landmark_arrays["n_faces"]

    # -- observations -------------------------------------------------------
    @cached_property
    def observations(self) -> list[Observation]:
        data = read_json(self.root / "observations.json")
        return [Observation.from_dict(d) for d in data["observations"]]

    def subset(self, names: Sequence[str]) -> "Corpus":
        """A view of this corpus that holds only the observations ``names`` (in corpus order).

        Frames, landmarks and audio are shared and unchanged (global frame indices stay valid); only
        :attr:`observations` is restricted, e.g. to leave held-out observations out of an evaluation.
        """
        wanted = set(names)
        missing = wanted - {o.name for o in self.observations}
        if missing:
            raise CorpusError(f"{self.root}: no observation named {sorted(missing)[0]!r}")
        view = Corpus(self.root)
        view.__dict__["observations"] = [o for o in self.observations if o.name in wanted]
        return view

    def observation(self, name: str) -> Observation:
        for obs in self.observations:
            if obs.name == name:
                return obs
        names = ", ".join(o.name for o in self.observations[:8])
        raise CorpusError(f"{self.root}: no observation named {name!r} (first few: {names} ...)")

    # -- frames -------------------------------------------------------------
    def locate(self, index: int) -> tuple[Source, int]:
        """The source holding global frame ``index`` and the frame's index within it."""
        if not 0 <= index < self.n_frames:
            raise IndexError(f"frame {index} is outside the corpus (0 .. {self.n_frames - 1})")
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self.sources[k], index - self.sources[k].frame_offset

    def _source_path(self, source: Source) -> Path:
        path = Path(source.path)
        if not path.exists():
            raise CorpusError(
                f"source video {path} (sha1 {source.sha1}) is missing; the corpus decodes frames "
                "from its source videos, so put the file back or rebuild the corpus"
            )
        if path.stat().st_size != source.size_bytes:
            raise CorpusError(f"source video {path} has changed since the corpus was built (size differs); rebuild it")
        return path

    @cached_property
    def _stored_frames(self) -> np.ndarray | None:
        path = self.root / "frames.npy"
        return np.load(path, mmap_mode="r", allow_pickle=False) if path.exists() else None

    def frame(self, index: int) -> np.ndarray:
        """Global frame ``index`` as (H, W, 3) uint8 RGB."""
        if self._stored_frames is not None:
            return np.asarray(self._stored_frames[index])
        source, local = self.locate(index)
        return media.read_frame(self._source_path(source), local)

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Frames ``start`` .. ``stop - 1`` in order, decoding each source sequentially."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        if self._stored_frames is not None:
            for i in range(start, stop):
                yield np.asarray(self._stored_frames[i])
            return
        i = start
        while i < stop:
            source, local = self.locate(i)
            local_stop = min(source.n_frames, local + (stop - i))
            for frame in media.iter_frames(self._source_path(source), start=local, stop=local_stop):
                yield frame
                i += 1
            if i < source.frame_offset + local_stop:
                raise CorpusError(f"{source.path}: decoded fewer frames than the corpus recorded; rebuild it")

    def observation_frames(self, name: str) -> Iterator[np.ndarray]:
        obs = self.observation(name)
        return self.iter_frames(obs.frame_start, obs.frame_stop)

    # -- audio --------------------------------------------------------------
    @cached_property
    def audio(self) -> np.ndarray:
        """All audio, mono float32 at :attr:`audio_sample_rate`."""
        import soundfile as sf

        path = self.root / "audio.flac"
        try:
            data, rate = sf.read(str(path), dtype="float32", always_2d=False)
        except (OSError, RuntimeError, sf.LibsndfileError) as exc:
            raise CorpusError(f"{path}: cannot read the corpus audio ({exc})") from None
        if rate != self.audio_sample_rate:
            raise CorpusError(f"{path}: sample rate {rate} differs from the manifest's {self.audio_sample_rate}")
        return data

    def observation_audio(self, name: str) -> np.ndarray:
        """One observation's audio, mono float32 at :attr:`audio_sample_rate`.

        Read from ``audio.flac`` by seeking to its first sample, so that a caller going through the
        observations one at a time holds one observation's audio, not the whole corpus's (0.67 GB for an
        hour at 44.1 kHz); once :attr:`audio` has been read, a slice of it."""
        obs = self.observation(name)
        if "audio" in self.__dict__:  # the whole audio is already in memory
            return self.audio[obs.sample_start:obs.sample_stop]
        return self.read_audio(obs.sample_start, obs.sample_stop)

    def read_audio(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start:stop`` of the corpus audio (the same values as ``audio[start:stop]``), read
        without decoding the rest of the file."""
        import soundfile as sf

        path = self.root / "audio.flac"
        try:
            with sf.SoundFile(str(path)) as f:
                if f.samplerate != self.audio_sample_rate:
                    raise CorpusError(f"{path}: sample rate {f.samplerate} differs from the manifest's "
                                      f"{self.audio_sample_rate}")
                start, stop = max(0, int(start)), min(int(stop), f.frames)
                f.seek(start)
                data = f.read(max(0, stop - start), dtype="float32", always_2d=False)
        except (OSError, RuntimeError, sf.LibsndfileError) as exc:
            raise CorpusError(f"{path}: cannot read the corpus audio ({exc})") from None
        return data

    # -- summary --------------------------------------------------------------
    def info(self) -> dict:
        """Machine-readable summary (what ``hierface corpus info --json`` prints)."""
        obs = self.observations
        return {
            "path": str(self.root),
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "n_sources": len(self.sources),
            "n_observations": len(obs),
            "n_observations_with_transcript": sum(1 for o in obs if o.transcript),
            "n_frames": self.n_frames,
            "fps": self.fps,
            "duration_s": self.n_frames / self.fps,
            "frame_size": list(self.frame_size),
            "audio_sample_rate": self.audio_sample_rate,
            "n_audio_samples": int(self.manifest["n_audio_samples"]),
            "landmark_scheme": self.landmark_scheme,
            "landmarker": self.manifest.get("landmarker", {}),
            "n_frames_without_face": int(self.manifest["n_frames_without_face"]),
            "n_frames_multiple_faces": int(self.manifest["n_frames_multiple_faces"]),
            "n_frames_unusable": int(self.manifest.get("n_frames_unusable", self.manifest["n_frames_without_face"])),
            "unusable_frames": dict(self.manifest.get("unusable_frames", {})),
            "mean_confidence": float(self.manifest.get("mean_confidence", float("nan"))),
            "frames_stored": self._stored_frames is not None,
            "split": self.manifest.get("split"),
        }
