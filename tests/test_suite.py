"""The evaluation suite: a held-out cohort, every number per patient and pooled, paired intervals, role checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from colonmapper.cli import main
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation.bootstrap import block_indices, paired_difference, verdict
from colonmapper.phantom.roles import RESERVED, check_disjoint, seeds_in_provenance

TINY = [
    "cohort.image_size=128",
    "cohort.frames_per_phase=60",
    "cohort.length_mm=380",
    "cohort.reject_count=6",
    "cohort.retrieval_step=1",
    "cohort.query_step=2",
    "cohort.min_matches=6",
    "cohort.test_seeds=[910,911]",
    "cohort.val_seeds=[912]",
    "bootstrap.samples=100",
    "input_size=96",  # every network at 96 px: describing is most of the suite's time
]


def tiny_conf(cohort_dir) -> dict:
    conf = {"cohort": {}, "bootstrap": {}}
    for kv in TINY:
        key, value = kv.split("=")
        group, _, name = key.rpartition(".")
        (conf[group] if group else conf)[name] = json.loads(value)
    conf["cohort"]["dir"] = str(cohort_dir)
    return conf


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """The suite on a tiny cohort of two test patients (and one validation patient for the handcrafted vocabulary)."""
    from colonmapper.suite import run_suite

    d = tmp_path_factory.mktemp("suite")
    summary = run_suite(tiny_conf(d / "cohort"), d / "out", device="cpu")
    return d, summary


# ------------------------------------------------------------------------------------------- bootstrap statistics
def test_blocks_are_contiguous_and_cover_n_rows():
    rng = np.random.default_rng(0)
    idx = block_indices(rng, 23, 5)
    assert len(idx) == 23 and idx.min() >= 0 and idx.max() < 23
    for b in range(4):  # every full block is a run of consecutive rows
        assert np.all(np.diff(idx[b * 5 : (b + 1) * 5]) == 1)


def test_paired_difference_of_a_constant_shift_is_that_shift_and_beats():
    values = [np.random.default_rng(s).random(30) for s in range(4)]
    lengths = [{"x": 30} for _ in values]

    def mean_of(shift):
        return lambda sel: float(np.mean(np.concatenate([values[p][i] + shift for p, _, i in sel])))

    d = paired_difference(mean_of(0.1), mean_of(0.0), lengths, samples=200)
    assert d["difference"] == pytest.approx(0.1)
    assert d["interval"] == pytest.approx([0.1, 0.1])
    assert d["verdict"] == "beats"
    same = paired_difference(mean_of(0.0), mean_of(0.0), lengths, samples=50)
    assert same["interval"] == [0.0, 0.0] and same["verdict"] == "within noise"


def test_an_interval_on_fewer_queries_than_a_block_says_too_few_queries():
    """9 queries in blocks of 10: every resample is the whole set, so the interval has no width whatever the
    differences are; that is no verdict."""
    diffs = np.array([-0.25, 0.4, 0.1, -0.1, 0.3, 0.0, 0.2, -0.05, 0.05])

    def stat(sign):
        return lambda sel: float(np.mean(np.concatenate([sign * diffs[i] for _, _, i in sel])))

    d = paired_difference(stat(1.0), stat(0.0), [{"q": 9}], samples=100, block=10)
    assert d["interval"][0] == pytest.approx(d["interval"][1]) and d["verdict"] == "too few queries"
    assert paired_difference(stat(1.0), stat(0.0), [{"q": 9}], samples=100, block=3)["verdict"] != "too few queries"


def test_paired_difference_of_noise_is_within_noise_and_its_interval_holds_the_estimate():
    rng = np.random.default_rng(1)
    a = [rng.normal(size=40) for _ in range(6)]
    b = [rng.normal(size=40) for _ in range(6)]
    lengths = [{"x": 40}] * 6

    def stat(v):
        return lambda sel: float(np.mean(np.concatenate([v[p][i] for p, _, i in sel])))

    d = paired_difference(stat(a), stat(b), lengths, samples=400, block=5)
    lo, hi = d["interval"]
    assert lo < d["difference"] < hi and lo < 0 < hi
    assert d["verdict"] == "within noise"
    assert verdict(-0.2, -0.1) == "worse"


# ------------------------------------------------------------------------------------------------------ roles
def test_a_held_out_seed_that_plays_a_training_role_is_refused():
    pretrain_seed = next(iter(RESERVED["pretraining of the shipped backbone (conf/pretrain.yaml)"]))
    with pytest.raises(ColonMapperError, match=f"seed {pretrain_seed} is both pretraining"):
        check_disjoint({"a suite test patient": [5, pretrain_seed]})
    with pytest.raises(ColonMapperError, match="seed 600 is both a suite test patient and a suite validation"):
        check_disjoint({"a suite test patient": [600], "a suite validation patient": [600]})
    check_disjoint({"a suite test patient": [600, 601], "a suite validation patient": [602]})  # disjoint: fine


def test_seeds_a_checkpoint_trained_on_are_read_from_its_provenance():
    prov = {"covis": ["/x/phantom/patient_0101/covis/exploration_00/covis.npz", "/y/patient_7/covis.npz"]}
    assert seeds_in_provenance(prov) == {101, 7}
    assert seeds_in_provenance({}) == set()


@pytest.mark.parametrize(
    "args, message",
    [
        (["cohort.test_seeds=[1003]"], "seed 1003 is both pretraining"),
        (["cohort.test_seeds=[600]", "cohort.val_seeds=[600]"], "seed 600 is both"),
        (["cohort.test_seeds=[600]", "cohort.val_seeds=[5600]", "cohort.reject_offset=5000"], "seed 5600 is both"),
        (["cohort.test_seeds=[600,600]"], "a seed is listed twice"),
        (["cohort.test_seeds=[]"], "cohort.test_seeds is empty"),
        (["bootstrap.level=1.5"], "bootstrap.level=1.5"),
        (["cohort.frames_per_phase=0"], "cohort.frames_per_phase=0"),
        (["cohort.overlap=nan"], "cohort.overlap=nan"),
        (["split=train"], "split='train'"),
        (["input_size=-64"], "input_size=-64"),
        (["center=mean"], "center='mean'"),
    ],
)
def test_bad_suite_options_are_one_line_before_any_work(tmp_path, capsys, args, message):
    code = main(["suite", f"cohort.dir={tmp_path / 'c'}", f"out={tmp_path / 'o'}", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "c").exists()  # nothing rendered


# ----------------------------------------------------------------------------------------------------- the suite
def test_suite_reports_every_model_per_patient_and_pooled_with_roles(suite_run):
    d, s = suite_run
    on_disk = json.loads((d / "out" / "suite.json").read_text())
    assert on_disk["format"] == "colonmapper-suite" and on_disk["split"] == "test"
    assert on_disk["seeds"]["test"] == [910, 911] and on_disk["seeds"]["validation"] == [912]
    assert on_disk["seeds"]["reject"] == {"910": 5910, "911": 5911, "912": 5912}
    assert set(on_disk["models"]) == {"phantom-pretrained", "untrained", "handcrafted"}
    for name, m in on_disk["models"].items():
        assert set(m["per_patient"]) == {"910", "911"}
        pooled = m["pooled"]
        for b in ("intra", "cross"):
            assert 0.0 < pooled["retrieval"][b]["mAP"] <= 1.0
            per = [m["per_patient"][p]["retrieval"][b]["queries"] for p in ("910", "911")]
            assert pooled["retrieval"][b]["queries"] == sum(per) > 0
        for group in ("all", "intra", "cross_entry", "cross_withdrawal"):
            for method in ("SI", "SI+R", "Bayes", "Bayes+R"):
                v = pooled["localization"][group][method]
                assert 0.0 <= v["pr_auc"] <= 1.0 and 0.0 <= v["top1_accuracy"] <= 1.0
                assert v["recovery_steps_median"] >= 0  # after the spliced jump
        diag = pooled["diagnostics"]["all"]
        assert 0.0 <= diag["true_node_scores_best"] <= diag["true_node_in_top7"] <= 1.0
        bayes = m["methods_compared"]["Bayes+R - SI+R.all.pr_auc"]
        assert bayes["difference"] == pytest.approx(
            pooled["localization"]["all"]["Bayes+R"]["pr_auc"] - pooled["localization"]["all"]["SI+R"]["pr_auc"]
        )
        assert (d / "out" / "records" / f"{name}.npz").is_file()
    # every model against the first, each metric with an interval that holds its estimate
    assert set(on_disk["comparisons"]) == {"untrained - phantom-pretrained", "handcrafted - phantom-pretrained"}
    for metrics in on_disk["comparisons"].values():
        for v in metrics.values():
            lo, hi = v["interval"]
            assert lo <= hi and v["verdict"] in ("beats", "worse", "within noise")
    cross = on_disk["comparisons"]["untrained - phantom-pretrained"]["retrieval.cross.mAP"]
    models = on_disk["models"]
    assert cross["difference"] == pytest.approx(
        models["untrained"]["pooled"]["retrieval"]["cross"]["mAP"]
        - models["phantom-pretrained"]["pooled"]["retrieval"]["cross"]["mAP"]
    )
    assert "| phantom-pretrained |" in (d / "out" / "table.md").read_text()


def test_pooled_map_is_the_mean_over_every_query_of_the_records(suite_run):
    from colonmapper.outputs import load_npz

    d, s = suite_run
    rec = load_npz(d / "out" / "records" / "phantom-pretrained.npz")
    aps = np.concatenate([rec[f"{p}/retrieval/cross/ap"] for p in (910, 911)])
    assert s["models"]["phantom-pretrained"]["pooled"]["retrieval"]["cross"]["mAP"] == pytest.approx(np.nanmean(aps))


def test_a_rerun_refuses_to_overwrite_and_a_cohort_of_other_settings_is_refused(suite_run, capsys):
    d, _ = suite_run
    base = ["suite", f"cohort.dir={d / 'cohort'}", "baselines=[]"]
    assert main([*base, *TINY, f"out={d / 'out'}"]) == 2
    assert "suite.json: output exists" in capsys.readouterr().err
    # another cohort setting on the same folder: refused, never mixed with the patients already built
    other = [a for a in TINY if not a.startswith("cohort.overlap")] + ["cohort.overlap=0.3"]
    assert main([*base, *other, f"out={d / 'out2'}"]) == 2
    assert "built with other cohort settings (overlap 0.5 != 0.3)" in capsys.readouterr().err


def test_a_checkpoint_trained_on_a_cohort_patient_is_refused(suite_run, capsys, tmp_path):
    from colonmapper.models import load_descriptor, save_checkpoint
    from colonmapper.models.networks import phantom_weights

    d, _ = suite_run
    leaky = save_checkpoint(
        load_descriptor(phantom_weights(), device="cpu"), tmp_path / "leaky.pt",
        provenance={"covis": [str(tmp_path / "phantom" / "patient_0911" / "covis" / "exploration_00" / "covis.npz")]},
    )  # fmt: skip
    code = main(["suite", *TINY, f"cohort.dir={d / 'cohort'}", f"checkpoints=[{leaky}]", "baselines=[]",
                 f"out={tmp_path / 'o'}"])  # fmt: skip
    assert code == 2 and "trained on phantom patient 911, a patient of this cohort" in capsys.readouterr().err


def test_unknown_checkpoint_and_mixed_inputs_are_one_line(suite_run, capsys, tmp_path):
    import torch

    from colonmapper.models import DescriptorNet, save_checkpoint

    d, _ = suite_run
    own_inputs = [a for a in TINY if not a.startswith("input_size")]  # each network at its own input
    base = ["suite", *own_inputs, f"cohort.dir={d / 'cohort'}", "baselines=[]", f"out={tmp_path / 'o'}"]
    assert main([*base, f"checkpoints=[{tmp_path / 'missing.pt'}]"]) == 2
    assert "missing.pt: checkpoint not found" in capsys.readouterr().err
    torch.manual_seed(0)
    wide = save_checkpoint(
        DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [128, 128], "pretrained": "none"}),
        tmp_path / "wide.pt",
    )
    assert main([*base, f"checkpoints=[phantom,{wide}]"]) == 2
    assert "not the same input; pass input_size=N" in capsys.readouterr().err


def test_sequence_centering_changes_retrieval_only(suite_run):
    from colonmapper.suite import run_suite

    d, s = suite_run
    conf = {**tiny_conf(d / "cohort"), "baselines": [], "center": "sequence"}
    summary = run_suite(conf, d / "centered", device="cpu")
    assert summary["center"] == "sequence" and s["center"] == "none"
    centered = summary["models"]["phantom-pretrained"]["pooled"]
    plain = s["models"]["phantom-pretrained"]["pooled"]
    assert centered["retrieval"]["cross"]["mAP"] != pytest.approx(plain["retrieval"]["cross"]["mAP"], abs=1e-6)
    assert centered["localization"] == plain["localization"]  # the filter still sees uncentred descriptors


def test_saved_records_load_back_to_the_same_numbers(suite_run):
    from colonmapper.suite import compare_records, load_records, summarize

    d, s = suite_run
    rec = load_records(d / "out" / "records" / "phantom-pretrained.npz")
    assert [r["seed"] for r in rec] == [910, 911]
    pooled = summarize(rec)
    want = s["models"]["phantom-pretrained"]["pooled"]
    assert pooled["retrieval"]["cross"]["mAP"] == pytest.approx(want["retrieval"]["cross"]["mAP"])
    assert pooled["localization"]["all"]["Bayes+R"]["pr_auc"] == pytest.approx(
        want["localization"]["all"]["Bayes+R"]["pr_auc"]
    )
    same = compare_records(rec, rec, {"samples": 20, "block": 10, "level": 0.9, "seed": 0})
    assert same["retrieval.cross.mAP"]["interval"] == [0.0, 0.0]


def test_lag_is_the_shift_that_best_aligns_reported_and_true_nodes():
    from colonmapper.suite import lag_of

    true = np.arange(40) // 2  # the true node advances one node every 2 query steps
    late = np.r_[np.zeros(4, int), true[:-4]]  # the report trails by 4 steps
    rec = [{"localization": {"x": {"true_node": true, "methods": {"Bayes": {"node": late}, "SI": {"node": true}}}}}]
    assert lag_of(rec, ("x",), "SI")["lag_query_steps"] == 0
    lag = lag_of(rec, ("x",), "Bayes")
    assert lag["lag_query_steps"] in (3, 4, 5) and lag["agreement_at_lag"] > lag["agreement_at_0"]


def test_recovery_counts_the_steps_until_the_node_is_near_the_truth_again():
    from colonmapper.suite import recovery_steps

    true = np.r_[np.arange(10), np.arange(30, 40)]  # a jump of 20 nodes at step 10
    node = np.r_[np.arange(10), [9, 12, 20, 29, 33, 35, 36, 37, 38, 39]]  # within 2 of the truth from step 14
    assert recovery_steps(node, true, 10) == 4
    assert recovery_steps(np.zeros(20, int), true, 10) == 10  # never: the steps left
    assert recovery_steps(node, np.r_[true[:14], [-1] * 6], 10) == 10  # unknown truth never counts as recovered
