"""Live synthesis: speech arriving in chunks -> mouth parameters with a bounded lookahead -> frames.

* :mod:`~hierface.live.features` -- incremental 50 Hz MFCCs (the batch values, frame for frame) and a
  causal cepstral mean normalisation;
* :mod:`~hierface.live.window` -- window predictors (output at frame t depends on speech frames
  t-P..t+F) and their streaming form with a lookahead of L <= F frames;
* :mod:`~hierface.live.idle` -- blinks at the speaker's own rate and keyframed behaviours on demand;
* :mod:`~hierface.live.session` -- one stream: audio in, stamped JPEG frames out, on one audio clock;
* :mod:`~hierface.live.offline` -- the same computation on a whole recording (``POST /animate``,
  the tests' reference).
"""

# how many due frames a stream reconstructs together (docs/live.md, "Batches"; chosen by measurement) and
# the most a session accepts; here rather than in ``session`` so the command line reads them without numpy
LIVE_BATCH = 4
MAX_BATCH = 16
MAX_HOLD_MS = 1000.0  # the longest a due frame may be held for its batch (``--batch-hold-ms``)
