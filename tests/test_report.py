"""formation.report: the sentence that says which weights a checkpoint deploys."""

from formation.report import averaged_policy_sentence


def test_the_report_names_the_averaged_or_the_single_snapshot():
    several = averaged_policy_sentence([384_000, 448_000, 1_088_000])
    assert "mean of the actor weights of 3 snapshots (384000 to 1088000 frames" in several
    single = averaged_policy_sentence([320_000])
    assert "the actor weights of the snapshot at 320000 frames" in single
    assert "mean" not in single
    assert averaged_policy_sentence([]) is None
