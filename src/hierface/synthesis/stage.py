"""The speech stage of ``hierface train``: SAM/HMCM for the speech-driven node.

After the hierarchy is built, the speech-driven node's per-frame appearance
parameters ``c`` (stored in ``params.npz``) and the corpus audio train the
speech model and the synthesisers, saved in ``MODEL/speech/`` and recorded in
the model manifest's ``stages.speech``.
"""

from __future__ import annotations

import logging
import os
import time
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np

from hierface.corpus.store import Corpus
from hierface.errors import CorpusError, ModelFileError
from hierface.speech.frontend import DEFAULT_FRONTEND
from hierface.speech.activity import silent_frames
from hierface.synthesis.pipeline import Observation, SpeechSynthesiser

log = logging.getLogger(__name__)

SPEECH_DIR = "speech"


def speech_node(model) -> str:
    """The node animated by speech (the mouth in model1 and model2)."""
    nodes = [n.name for n in model.spec.nodes if n.animation == "speech"]
    if not nodes:
        raise ModelFileError(f"hierarchy {model.spec.name!r} has no node with animation = \"speech\"")
    return nodes[0]


def model_corpus(model, corpus: str | os.PathLike | None = None) -> Corpus:
    """The corpus a model was trained on (or ``corpus`` if given), checked to match."""
    path = corpus if corpus is not None else model.manifest.get("corpus", {}).get("path")
    if path is None or not Path(path).exists():
        raise CorpusError(f"the corpus this model was trained on ({path}) is missing; pass it with --corpus")
    c = Corpus(path)
    if c.n_frames != model.n_frames:
        raise CorpusError(f"{path} has {c.n_frames} frames but the model was trained on {model.n_frames}; "
                          "is it the same corpus?")
    return c


def node_observations(model, corpus: Corpus, node: str, *, names: Sequence[str] | None = None,
                      key: str = "c") -> list[Observation]:
    """Per-observation appearance tracks of ``node`` (video rate, NaN rows unused) with their audio and,
    where the corpus has word alignments, their silent frames.

    The audio is not read here: each observation carries a reader of its own samples
    (:meth:`Corpus.observation_audio`), called when its features are computed, so the speech stage holds
    one observation's audio at a time rather than the corpus's."""
    params = model.params(node)[key]
    wanted = None if names is None else set(names)
    out = []
    for o in corpus.observations:
        if wanted is not None and o.name not in wanted:
            continue
        silent = silent_frames(o.words, o.n_frames, fps=corpus.fps) if o.words else None
        out.append(Observation(o.name, np.asarray(params[o.frame_start:o.frame_stop], np.float64),
                               partial(corpus.observation_audio, o.name), corpus.audio_sample_rate, corpus.fps,
                               silent))
    return out


def train_speech_stage(model, *, corpus: str | os.PathLike | None = None, methods: Sequence[str] = ("sam", "hmcm", "regress"),
                       n_states: int = 120, n_clusters: int = 120, appearance_energy: float = 0.65,
                       speech_energy: float = 0.98, speech_deltas: int = 0, delta_window: int = 2, seed: int = 0,
                       speech_frontend: str = DEFAULT_FRONTEND, speech_n_mfcc: int = 13, regress_options: dict | None = None,
                       progress=None) -> SpeechSynthesiser:
    """Fit and save the speech synthesisers of ``model`` (a saved HierarchicalModel).

    ``speech_deltas``/``delta_window``, ``speech_frontend``/``speech_n_mfcc``, ``regress_options``: see
    :meth:`SpeechSynthesiser.fit` (0 and 13 = thesis; the front end's default is ``vtln``, the thesis's
    ``cmn``)."""
    t0 = time.perf_counter()
    c = model_corpus(model, corpus)
    node = speech_node(model)
    obs = node_observations(model, c, node)
    synth = SpeechSynthesiser.fit(obs, node=node, methods=methods, n_states=n_states, n_clusters=n_clusters,
                                  appearance_energy=appearance_energy, speech_energy=speech_energy,
                                  speech_deltas=speech_deltas, delta_window=delta_window, seed=seed,
                                  speech_frontend=speech_frontend, speech_n_mfcc=speech_n_mfcc,
                                  regress_options=regress_options, progress=progress)
    synth.save(Path(model.root) / SPEECH_DIR)
    info = {"node": node, "methods": list(methods), "seconds": round(time.perf_counter() - t0, 1),
            **{k: v for k, v in synth.settings.items() if k != "skipped_observations"},
            "n_skipped_observations": len(synth.settings.get("skipped_observations", {}))}
    model.add_stage("speech", info)
    return synth


def load_speech_stage(model) -> SpeechSynthesiser:
    return SpeechSynthesiser.load(Path(model.root) / SPEECH_DIR)
