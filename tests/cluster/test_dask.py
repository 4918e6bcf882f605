"""Corpus build and training on Dask: the synchronous scheduler, then real worker processes.

Both are compared with the single-process path on the same small real corpus (two GRID clips,
trained in chunks of 50 frames so the texture pass has a merge tree of three chunk models).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hierface.cluster.dask_run import SYNC, ClusterError, open_client
from hierface.corpus.build import build_corpus
from hierface.corpus.store import Corpus
from hierface.hierarchy.build import TrainSettings, train_hierarchy
from hierface.hierarchy.model import HierarchicalModel
from hierface.hierarchy.spec import load_spec
from tests.model_checks import assert_same_model

SETTINGS = TrainSettings(chunk_size=50, subsample=40, merge_energy=0.99, max_components=60)


@pytest.fixture(scope="module")
def two_clips(grid_clips) -> list[str]:
    return [str(c) for c in grid_clips[:2]]


@pytest.fixture(scope="module")
def local_corpus(two_clips, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dask") / "corpus_local"
    build_corpus(two_clips, out, jobs=1, progress=False)
    return out


@pytest.fixture(scope="module")
def local_model(local_corpus, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dask") / "model_local"
    train_hierarchy(local_corpus, load_spec("model2"), out, settings=SETTINGS, jobs=1)
    return out


def _assert_same_corpus(a: Path, b: Path) -> None:
    ca, cb = Corpus(a), Corpus(b)
    assert ca.n_frames == cb.n_frames > 100
    np.testing.assert_array_equal(ca.landmarks, cb.landmarks)
    np.testing.assert_array_equal(ca.no_face, cb.no_face)
    assert [o.name for o in ca.observations] == [o.name for o in cb.observations]


def test_synchronous_scheduler_builds_and_trains_the_same(two_clips, local_corpus, local_model, tmp_path):
    build_corpus(two_clips, tmp_path / "corpus", progress=False, client=SYNC)
    _assert_same_corpus(local_corpus, tmp_path / "corpus")
    train_hierarchy(tmp_path / "corpus", load_spec("model2"), tmp_path / "model", settings=SETTINGS, client=SYNC)
    assert_same_model(local_model, tmp_path / "model")
    assert not (tmp_path / "model" / ".stream").exists()


def test_local_cluster_of_two_worker_processes_gives_the_same(two_clips, local_corpus, local_model, tmp_path):
    with open_client(workers=2, say=lambda m: None) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        envs = client.run(lambda: {k: __import__("os").environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_",
                                                                                 "OPENBLAS_NUM_THREADS")})
        # glibc's adaptive mmap threshold stays on (no trim variable); BLAS stays single-threaded
        assert all(e == {"MALLOC_TRIM_THRESHOLD_": None, "OPENBLAS_NUM_THREADS": "1"} for e in envs.values())
        build_corpus(two_clips, tmp_path / "corpus", progress=False, client=client)
        train_hierarchy(tmp_path / "corpus", load_spec("model2"), tmp_path / "model", settings=SETTINGS,
                        client=client)
    _assert_same_corpus(local_corpus, tmp_path / "corpus")
    assert_same_model(local_model, tmp_path / "model")


def test_cluster_options_are_checked(monkeypatch):
    with open_client() as client:
        assert client is None
    with pytest.raises(ClusterError, match="not both"):
        with open_client(scheduler="tcp://127.0.0.1:1", workers=2):
            pass
    with pytest.raises(ClusterError, match=">= 1"):
        with open_client(workers=0):
            pass
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://127.0.0.1:9")  # nothing listens there
    with pytest.raises(ClusterError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        with open_client(timeout=1.0):
            pass


def test_partial_models_travel_as_dask_data_and_only_summaries_and_finals_return(local_corpus, local_model,
                                                                                tmp_path, monkeypatch):
    import hierface.cluster.dask_run as dask_run
    import hierface.hierarchy.build as build
    from hierface.models.pca import PCAModel

    def no_files(*_a, **_k):
        raise AssertionError("a partial model was written to the shared file system")

    monkeypatch.setattr(build, "save_partial", no_files)
    calls: list[list] = []
    real_compute = dask_run.compute

    def spy(client, tasks, **kw):
        out = real_compute(client, tasks, **kw)
        calls.append(list(out))
        return out

    monkeypatch.setattr(dask_run, "compute", spy)
    train_hierarchy(local_corpus, load_spec("model2"), tmp_path / "model", settings=SETTINGS, client=SYNC)
    assert len(calls) == 2  # the texture pass, then the encoding pass
    textures, encoding = calls
    summaries = [r for r in textures if isinstance(r, dict)]
    finals = [r for r in textures if isinstance(r, tuple)]
    assert len(summaries) == 3 and all("leaves" not in s and "alpha" in s for s in summaries)  # 3 chunks of 50
    assert len(finals) == 2 * 4  # model2: face and mouth, four channels each
    assert all(isinstance(m, PCAModel) and peak >= m.n_components for m, peak in finals)
    # the encoding pass: one block of 250 rows (the 150 used frames), then the summed scatters per node
    (block, scatters) = encoding
    assert "scatter" not in block and block["first_row"] == 0 and set(block["res2"]) == {"mouth"}
    assert set(scatters) == {"face", "mouth"} and all(np.allclose(S, S.T) for S in scatters.values())
    assert_same_model(local_model, tmp_path / "model")


def test_encoding_blocks_sum_to_the_single_process_scatter(local_corpus, tmp_path, monkeypatch):
    """Runs of 50 rows and chunks of 100: two encoding tasks of 100 and 50 rows, their scatters summed."""
    import hierface.hierarchy.build as build

    monkeypatch.setattr(build, "_ENCODE_ROWS", 50)
    settings = TrainSettings(chunk_size=100, subsample=40, merge_energy=0.99, max_components=60)
    train_hierarchy(local_corpus, load_spec("model2"), tmp_path / "one", settings=settings, jobs=1)
    train_hierarchy(local_corpus, load_spec("model2"), tmp_path / "sync", settings=settings, client=SYNC)
    assert_same_model(tmp_path / "one", tmp_path / "sync")
    one, sync = HierarchicalModel.load(tmp_path / "one"), HierarchicalModel.load(tmp_path / "sync")
    for name in one.node_names:
        for kind in ("b_g", "b_l", "b_h", "b_s"):  # the same runs of rows: the same float32 products
            np.testing.assert_array_equal(one.params(name)[kind], sync.params(name)[kind])
        np.testing.assert_allclose(one.node_model(name).appearance.eigenvalues_,
                                   sync.node_model(name).appearance.eigenvalues_, rtol=1e-10)


def test_progress_in_a_log_is_a_few_lines_not_bar_redraws(capsys):
    """stderr not a terminal (pytest captures it): ``compute(progress=True)`` writes ``LABEL: k/n tasks done``
    lines, at most one per interval and always the last, and no carriage-return redraws."""
    import io

    import dask
    from distributed import Client

    from hierface.cluster.dask_run import compute, report_progress

    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as client:
        tasks = [dask.delayed(pow)(i, 2) for i in range(5)]
        assert compute(client, tasks, progress=True, label="squares") == [0, 1, 4, 9, 16]
        err = capsys.readouterr().err
        assert "squares: 5/5 tasks done" in err and "\r" not in err
        every = io.StringIO()
        report_progress(client.compute([dask.delayed(pow)(i, 3) for i in range(4)]), label="c", stream=every,
                        every_s=0.0)
        assert every.getvalue().splitlines() == [f"c: {k}/4 tasks done" for k in range(1, 5)]
        last = io.StringIO()
        report_progress(client.compute([dask.delayed(pow)(i, 3) for i in range(4)]), label="c", stream=last,
                        every_s=1e9)
        assert last.getvalue().splitlines() == ["c: 4/4 tasks done"]
