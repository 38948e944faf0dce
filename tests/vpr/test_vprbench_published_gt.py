"""VPR-Bench's own published ``ground_truth_new.npy`` files (Python 2 pickles) read through the restricted
unpickler and drive ``hbvpr evaluate --similarity S --gt FILE`` for all 12 in ``$HBVPR_DATA/vprbench_gt``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hbvpr.cli import main
from hbvpr.vpr import groundtruth as g

# dataset -> (n_query = rows in the file, n_ref); n_ref is VPR-Bench's reference count where the file lists
# a few indices past the end (17places, GardensPointWalking: clipped by TOP_OVERFLOW_SLACK), else
# the largest index + 1.
DATASETS = {
    "17places": (406, 406), "CrossSeason_CoHOG_Dataset": (191, 191), "ESSEX3IN1_dataset": (210, 210),
    "GardensPointWalking": (200, 200), "GardensPoint_TN": (400, 200), "Living": (32, 32),
    "Nordland": (2760, 27592), "Pittsburgh": (1000, 23000), "SPEDTEST": (607, 607),
    "Synthia-NightToFall": (813, 911), "Tokyo247": (315, 4104), "inria_holidays": (300, 512),
}


@pytest.fixture(scope="module")
def gt_dir(data_dir):
    path = data_dir / "vprbench_gt"
    if not path.is_dir():
        pytest.skip(f"reference material not found: {path}")
    return path


def test_python2_pickle_is_what_the_files_hold(gt_dir):
    payload = (gt_dir / "Living" / "ground_truth_new.npy").read_bytes()
    assert b"cnumpy.core.multiarray\n_reconstruct" in payload and b"U\x01b" in payload  # SHORT_BINSTRING 'b'


def test_living_hand_checked(gt_dir):
    gt = g.load_vprbench_npy(gt_dir / "Living" / "ground_truth_new.npy", 32, 32)
    assert (gt.n_query, gt.n_ref) == (32, 32)
    assert gt.refs(0).tolist() == [0, 1]
    assert gt.refs(1).tolist() == [0, 1, 2]
    assert gt.refs(15).tolist() == [14, 15, 16]
    assert gt.refs(31).tolist() == [30, 31]


def test_gardens_point_tn_hand_checked(gt_dir):
    gt = g.load_vprbench_npy(gt_dir / "GardensPoint_TN" / "ground_truth_new.npy", 400, 200)
    assert gt.refs(0).tolist() == [0, 1, 2, 3]
    assert gt.refs(2).tolist() == [0, 1, 2, 3, 4, 5]
    assert gt.refs(100).tolist() == [97, 98, 99, 100, 101, 102, 103]
    assert gt.refs(199).tolist() == [196, 197, 198, 199]
    assert gt.refs(200).tolist() == [] and gt.refs(399).tolist() == []  # VPR-Bench's [-1]: no match
    assert int(gt.has_match().sum()) == 200


def test_gardens_point_walking_top_overflow_clipped(gt_dir):
    gt = g.load_vprbench_npy(gt_dir / "GardensPointWalking" / "ground_truth_new.npy", 200, 200)
    assert gt.refs(199).tolist() == [197, 198, 199]  # the file lists 197..201; 200, 201 lie past the end
    assert gt.refs(15).tolist() == [13, 14, 15, 16, 17]


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_evaluate_cli_reads_each_published_file(gt_dir, tmp_path, name, capsys):
    n_query, n_ref = DATASETS[name]
    gt_path = gt_dir / name / "ground_truth_new.npy"
    gt = g.load_vprbench_npy(gt_path, n_query, n_ref)
    # int8 scores (Nordland's 2760 x 27592 is 76 MB): query q's best is its first correct reference, or
    # reference 0 for a query without one (wrong by definition)
    s = np.zeros((n_query, n_ref), np.int8)
    first = np.array([gt.refs(q)[0] if len(gt.refs(q)) else 0 for q in range(n_query)])
    s[np.arange(n_query), first] = 1
    s_path = tmp_path / "S.npy"
    np.save(s_path, s)
    del s
    out_json = tmp_path / "r.json"
    assert main(["evaluate", "--similarity", str(s_path), "--gt", str(gt_path), "--json", str(out_json)]) == 0
    r = json.loads(out_json.read_text())["results"][0]
    assert (r["n_query"], r["n_ref"]) == (n_query, n_ref)
    with_match = int(gt.has_match().sum())
    assert r["recall_at"]["1"] == pytest.approx(with_match / n_query)
    assert f"{n_query} queries x {n_ref} references" in capsys.readouterr().out
