"""A synthetic speaker: offline TTS + an animated face photo, for trying hierface without data.

``generate_speaker(out_dir, minutes=3, seed=0)`` writes a GRID-like corpus
(per-sentence clips with word alignments, a joined video, true landmarks).
"""

from hierface.synthspeaker.generate import GeneratedSpeaker, default_sentences, generate_speaker

__all__ = ["GeneratedSpeaker", "default_sentences", "generate_speaker"]
