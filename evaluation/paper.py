"""The paper's published pose errors, as data: Hau, Bultmann, Behnke, "Object-level 3D Semantic
Mapping using a Network of Smart Edge Sensors" (IRC 2022), Tables I and II.

Tables I and II: five BEHAVE sequences with four Kinects, three stages each: PnP only, PnP + ICP on the sensor
("local"), PnP + ICP on the backend. Table I uses the dataset's segmentation (beside our
ground-truth-mask rows), Table II the online segmentation (beside our online rows). Every
entry is (E_trans cm, s_trans cm, E_rot deg, s_rot deg): mean and standard deviation.
The same protocol as ours on different data: a row of the paper and a row of ours are not
one experiment. Tables III and IV (IoU): their total per sequence.
"""
from __future__ import annotations

SEQUENCES = ("chairblack hand", "chairblack sit", "chairwood hand", "chairwood sit", "tablesquare move")
STAGES = ("pnp", "icp_sensor", "icp_backend")  # the stage names of evaluation.evaluate
TABLE_TITLES = {"gt": "Table I (the dataset's segmentation)", "online": "Table II (online segmentation)"}

# (table, stage) -> one (E_trans, s_trans, E_rot, s_rot) per sequence, in SEQUENCES order.
TABLES = {
    ("gt", "pnp"): ((5.87, 3.60, 4.48, 3.98), (5.23, 2.46, 5.64, 6.97), (10.79, 6.21, 10.09, 11.14),
                    (13.17, 5.03, 7.14, 6.23), (12.56, 7.81, 17.51, 11.65)),
    ("gt", "icp_sensor"): ((3.40, 3.08, 3.33, 2.78), (5.03, 2.70, 5.74, 6.95), (6.37, 4.68, 8.23, 11.37),
                           (5.50, 1.31, 5.44, 5.98), (7.82, 8.29, 3.37, 3.69)),
    ("gt", "icp_backend"): ((2.88, 3.11, 3.52, 2.92), (6.16, 2.38, 6.24, 6.78), (6.35, 4.73, 6.16, 8.73),
                            (5.30, 1.53, 5.38, 5.73), (8.01, 8.19, 3.93, 6.08)),
    ("online", "pnp"): ((7.48, 9.22, 7.27, 8.49), (8.09, 6.49, 11.34, 13.02), (9.05, 6.05, 10.52, 15.37),
                        (5.42, 3.40, 8.52, 4.63), (15.76, 11.12, 18.34, 11.39)),
    ("online", "icp_sensor"): ((6.99, 8.23, 6.50, 10.05), (7.54, 6.48, 8.71, 8.58), (6.47, 4.42, 10.51, 15.16),
                               (5.38, 3.04, 6.96, 3.37), (8.65, 6.85, 6.83, 8.95)),
    ("online", "icp_backend"): ((7.42, 7.93, 6.75, 9.53), (8.18, 6.53, 10.79, 11.34), (7.36, 4.04, 8.32, 14.09),
                                (5.50, 3.17, 6.29, 2.56), (8.95, 6.51, 7.52, 9.19)),
}

# Tables III and IV, the IoU of the object re-projected into each camera against the annotated
# mask (PnP + ICP on the sensors), their "total" column: (table, "mesh" | "submap") -> one
# total per sequence, in SEQUENCES order.
IOU_TOTALS = {
    ("gt", "mesh"): (0.73, 0.50, 0.61, 0.59, 0.68),
    ("gt", "submap"): (0.60, 0.47, 0.66, 0.58, 0.72),
    ("online", "mesh"): (0.67, 0.51, 0.59, 0.58, 0.62),
    ("online", "submap"): (0.57, 0.44, 0.53, 0.38, 0.62),
}

# The generator's scenarios (docs/recordings.md) and the paper's sequences that show the same
# situation: a chair pushed by a person, a person sitting on a chair, a table pushed. The lab
# holds all three (a pushed chair, a seated person, a table), so it stands beside all five.
SCENARIO_SEQUENCES = {
    "chair_hand": ("chairblack hand", "chairwood hand"),
    "two_chairs": ("chairblack hand", "chairwood hand"),
    "chair_sit": ("chairblack sit", "chairwood sit"),
    "chair_sit_alike": ("chairblack sit", "chairwood sit"),
    "table_moved": ("tablesquare move",),
    "lab": SEQUENCES,
}


def table_of(config: str) -> str:
    """Which of the paper's tables stands beside one of our input configurations."""
    return "online" if config == "online" else "gt"


def mean_errors(config: str, stage: str, sequences=SEQUENCES) -> tuple[float, float] | None:
    """The mean of E_trans (cm) and E_rot (deg) over `sequences`, or None where the paper has no
    such row (our "fused on the backend" stage, or no matching sequence)."""
    rows = TABLES.get((table_of(config), stage))
    picked = [rows[SEQUENCES.index(s)] for s in sequences] if rows else []
    if not picked:
        return None
    return sum(r[0] for r in picked) / len(picked), sum(r[2] for r in picked) / len(picked)


def matching_sequences(scenario: str | None) -> tuple[str, ...]:
    """The paper's sequences that show the situation of one of the generator's scenarios."""
    return SCENARIO_SEQUENCES.get(scenario or "", ())
