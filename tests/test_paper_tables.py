"""The paper's Tables I and II as data (evaluation.paper) and where the report prints them."""
import pytest

from evaluation import paper
from evaluation.report import PAPER_TABLES, paper_figure, paper_scenario_figure, paper_table_rows, write_report


def test_every_sequence_and_stage_of_both_tables():
    for table in ("gt", "online"):
        for stage in paper.STAGES:
            rows = paper.TABLES[(table, stage)]
            assert len(rows) == len(paper.SEQUENCES) == 5
            assert all(len(r) == 4 and all(v > 0 for v in r) for r in rows)
    assert len(paper_table_rows()) == 15


def test_the_means_beside_our_rows_are_those_of_the_five_sequences():
    # Table I, PnP + ICP on the backend: 2.88, 6.16, 6.35, 5.30, 8.01 cm; 3.52, 6.24, 6.16, 5.38, 3.93 deg.
    assert paper_figure("gt-masks+gt-keypoints", "icp_backend") == "5.74 cm / 5.05 deg"
    assert paper_figure("online", "icp_sensor") == "7.01 cm / 7.90 deg"
    assert PAPER_TABLES[("online", "pnp")][4] == (15.76, 18.34)  # tablesquare move: E_trans, E_rot


def test_a_scenario_stands_beside_the_paper_sequences_of_its_situation():
    assert paper_scenario_figure("gt-masks+zoo-keypoints", "pnp", "table_moved") == \
        "12.56 cm / 17.51 deg (tablesquare move)"
    # chairblack sit and chairwood sit, Table II: (8.18 + 5.50) / 2 cm, (10.79 + 6.29) / 2 deg.
    assert paper_scenario_figure("online", "icp_backend", "chair_sit") == \
        "6.84 cm / 8.54 deg (sit: chairblack, chairwood)"
    assert paper_scenario_figure("online", "pnp", "lab") == paper_figure("online", "pnp") + " (all five)"
    assert paper_scenario_figure("online", "backend", "chair_sit") == "-"  # our fused stage: no row of the paper
    assert paper_scenario_figure("online", "pnp", "far") == "-"
    assert paper_scenario_figure("online", "pnp", None) == "-"


def _summary(n):
    return dict(n=n, t_mean_cm=1.0, t_std_cm=0.5, r_mean_deg=2.0, r_std_deg=1.0)


def test_the_report_prints_the_paper_beside_each_sequence(tmp_path):
    stages = ("pnp", "icp_sensor", "icp_backend", "backend")
    seqs = {"seq_sit": "chair_sit", "seq_move": "table_moved"}
    results = dict(
        sources=list(seqs), backend="inprocess", notes=[],
        configs=[dict(name="online", note="zoo segmentation and keypoint models")],
        summary={f"online|{s}": _summary(4) for s in stages},
        summary_by_sequence={f"{q}|online|{s}": _summary(2) for q in seqs for s in stages},
        missed={f"{q}|online": dict(missed={s: 0 for s in stages}, gt={s: 2 for s in stages},
                                    false={s: 0 for s in stages}) for q in seqs},
        scenarios={f"{q}|online": sc for q, sc in seqs.items()}, iou=[], bandwidth={}, tracking={})
    text = write_report(tmp_path / "report.md", results).read_text()
    lines = text.splitlines()
    sit_backend_icp = [ln for ln in lines if ln.startswith("| seq_sit | online | PnP + ICP on the backend |")]
    assert sit_backend_icp == ["| seq_sit | online | PnP + ICP on the backend | 2 | 1.00 ± 0.50 | 2.00 ± 1.00 | "
                               "6.84 cm / 8.54 deg (sit: chairblack, chairwood) |"]
    assert "| tablesquare move | PnP + ICP on the backend | 8.01 ± 8.19 | 3.93 ± 6.08 | 8.95 ± 6.51 | 7.52 ± 9.19 |" in lines
    assert sum(ln.startswith(("| chair", "| tablesquare")) for ln in lines) == 15
    assert "Tables III and IV" in text  # the paper's IoU beside ours


@pytest.mark.parametrize("config", ["gt-masks+gt-keypoints", "gt-masks+zoo-keypoints"])
def test_ground_truth_masks_stand_beside_table_one(config):
    assert paper.table_of(config) == "gt" and paper.table_of("online") == "online"
