"""formation.training.report: the sentence that says which weights a checkpoint deploys, and
the classical controller's rows."""

import torch

from formation.config import EnvConfig
from formation.control.shield import check_shield_options
from formation.training.report import averaged_policy_sentence, classical_rows


def test_the_report_names_the_averaged_or_the_single_snapshot():
    several = averaged_policy_sentence([384_000, 448_000, 1_088_000])
    assert "mean of the actor weights of 3 snapshots (384000 to 1088000 frames" in several
    single = averaged_policy_sentence([320_000])
    assert "the actor weights of the snapshot at 320000 frames" in single
    assert "mean" not in single
    assert averaged_policy_sentence([]) is None


def test_the_classical_rows_follow_their_arguments_and_leave_the_rng_alone():
    state = torch.get_rng_state()
    config = EnvConfig().replace(world={"max_steps": 20}).to_dict()
    rows = classical_rows(["paper-3"], 1, config, shield=check_shield_options())
    assert [(r["policy"], r["formation"], r["num_layouts"]) for r in rows] == [
        ("classical", "paper-3", 1),
        ("classical + shield", "paper-3", 1),
    ]
    assert torch.equal(torch.get_rng_state(), state)
    assert [r["policy"] for r in classical_rows(["paper-3"], 1, config)] == ["classical"]
