"""Cross-fitted calibration evidence: no query is searched by an embedder that learned from it."""

from dataclasses import replace

import numpy as np
import pytest

import indexer.cross_fit as cross_fit
from indexer.csv_files import LabelledQuery, read_queries_csv
from roboeye.backends import RootSiftVladEmbedder
from roboeye.backends.rootsift_vlad import VladConfig
from roboeye.identify import IdentifyCatalog
from roboeye.rerank import RerankCatalog


def _queries(items: str) -> list[LabelledQuery]:
    return [LabelledQuery(f"q{n}", item) for n, item in enumerate(items)]


def test_folds_are_runs_of_each_items_queries_in_file_order():
    queries = _queries("aabababbcb")  # a: q0 q1 q3 q5; b: q2 q4 q6 q7 q9; c: q8
    fold = cross_fit.fold_of(queries, 2)
    assert [fold[f"q{n}"] for n in (0, 1, 3, 5)] == [0, 0, 1, 1]
    assert [fold[f"q{n}"] for n in (2, 4, 6, 7, 9)] == [0, 0, 0, 1, 1]
    assert fold["q8"] == 0
    with pytest.raises(ValueError, match="at least 2 folds"):
        cross_fit.fold_of(queries, 1)


def test_each_fold_is_searched_by_an_embedder_fitted_on_the_others(coil_root, coil_protocol, monkeypatch):
    _, train, _ = coil_protocol
    fitted = read_queries_csv(train)
    scored = fitted[1:]  # both folds, one query not scored
    fold = cross_fit.fold_of(fitted, 2)
    small = RootSiftVladEmbedder(VladConfig(codebook_size=16, min_training_photos=4))
    catalog = replace(IdentifyCatalog.load(coil_root), embedder=small)
    query_of_photo: dict[int, str] = {}  # id of each decoded photo array -> its query
    calls: list[tuple[set[str], set[str]]] = []  # (trained on, searched)
    real_load, real_collect = cross_fit.load_training_photos, cross_fit.collect_evidence
    real_fit = RootSiftVladEmbedder.fit

    def load(queries):
        photos = real_load(queries)
        loads.extend(q.query_id for q in queries)
        query_of_photo.update({id(photo): q.query_id for q in queries for photo, _ in photos})
        return photos

    def fit(self, images, item_ids=(), training=()):
        calls.append(({query_of_photo[id(photo)] for photo, _ in training}, set()))
        return real_fit(self, images, item_ids, training)

    def collect(fold_catalog, rerank, held_out, *args, **kwargs):
        assert fold_catalog.embedder is not small and fold_catalog.gate is None
        calls[-1][1].update(q.query_id for q in held_out)
        return real_collect(fold_catalog, rerank, held_out, *args, **kwargs)

    loads: list[str] = []
    monkeypatch.setattr(cross_fit, "load_training_photos", load)
    monkeypatch.setattr(RootSiftVladEmbedder, "fit", fit)
    monkeypatch.setattr(cross_fit, "collect_evidence", collect)
    evidence = cross_fit.cross_fitted_evidence(
        catalog, RerankCatalog.load(coil_root), fitted, scored, 2, 8, progress=lambda _: None
    )
    assert [ev.query.query_id for ev in evidence] == [q.query_id for q in scored]
    assert len(calls) == 2
    assert sorted(loads) == sorted(q.query_id for q in fitted)  # each query's photos decoded once
    for trained_on, searched in calls:
        (held_fold,) = {fold[q] for q in searched}
        assert trained_on == {q.query_id for q in fitted if fold[q.query_id] != held_fold}
    assert set().union(*(s for _, s in calls)) == {q.query_id for q in scored}
    assert all(np.isfinite(ev.geo).all() and len(ev.stage.items) for ev in evidence)


def test_a_query_outside_the_training_queries_and_a_failing_fold_are_named(coil_root, coil_protocol):
    _, train, _ = coil_protocol
    fitted = read_queries_csv(train)
    catalog = IdentifyCatalog.load(coil_root)
    rerank = RerankCatalog.load(coil_root)
    with pytest.raises(ValueError, match="not among the embedder's training queries"):
        cross_fit.cross_fitted_evidence(catalog, rerank, fitted[:4], fitted[4:6], 2, 8)
    with pytest.raises(ValueError, match="cross-fitting fold 1 of 2: learned whitening needs at least"):
        cross_fit.cross_fitted_evidence(catalog, rerank, fitted, fitted, 2, 8, progress=lambda _: None)
