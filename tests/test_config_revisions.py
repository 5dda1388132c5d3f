"""A revision that changes several sections is one change, everywhere: the store takes a
whole config at once, and a running stage takes every section of a revision together (never
a mixture of old and new sections, validated or driven). No process: a stage's bookkeeping
is constructed without I/O and fed the messages the api stage would publish."""

from __future__ import annotations

import json

import pytest

from atlas_cueing.config import SECTIONS, PlatformConfig, default_config
from atlas_cueing.config_change import ChangeRefusedError, with_section, with_sections
from atlas_cueing_services.api import revision_messages
from atlas_cueing_services.stage import Stage


def changed(cfg: PlatformConfig, **sections: dict) -> PlatformConfig:
    data = cfg.model_dump(mode="json")
    for s, v in sections.items():
        data[s] = {**data[s], **v}
    return PlatformConfig.model_validate(data)


# 1250 Hz and a 2.5 ms watchdog are valid together (three periods are 2.4 ms); either alone
# is not: 2.5 ms is less than three periods at 1000 Hz, and 1250 Hz alone leaves 50 ms (fine),
# so the pair is refused only one way round. Both orders are tried below.
FAST = {"rates": {"control_hz": 1250.0}, "stages": {"command_timeout_ms": 2.5, "ride_through_ms": 2.5}}


def test_sections_valid_only_together_are_taken_together_and_refused_apart():
    base = default_config()
    data = base.model_dump(mode="json")
    both = with_sections(base, {s: {**data[s], **v} for s, v in FAST.items()})
    assert both.rates.control_hz == 1250.0 and both.stages.command_timeout_ms == 2.5
    with pytest.raises(ChangeRefusedError) as e:
        with_section(base, "stages", {**data["stages"], **FAST["stages"]})
    assert any("three control periods" in d["reason"] for d in e.value.detail)
    with pytest.raises(ChangeRefusedError) as e:
        with_sections(base, {"rates": data["rates"], "teleporter": {}})
    assert e.value.status == 404


class Recorder(Stage):
    name = "recorder"

    def __init__(self, cfg: PlatformConfig) -> None:
        super().__init__(cfg)
        self.applied: list[PlatformConfig] = []
        self.applying_live = True

    def on_config(self, cfg: PlatformConfig) -> None:
        self.applied.append(cfg)


def publish(stage: Stage, revision: int, old: PlatformConfig, new: PlatformConfig) -> None:
    for msg in revision_messages(revision, old, new).values():
        stage._take_section(json.loads(msg), at_start=False)


def test_a_stage_takes_a_revision_of_several_live_sections_as_one_retune():
    base = default_config()
    new = changed(base, cueing={"tilt": {**base.cueing.tilt.model_dump(), "gain": 0.7}},
                  drives={"max_wheel_speed_rad_s": 70.0})
    st = Recorder(base)
    publish(st, 2, base, new)
    assert len(st.applied) == 1, "one retune for the revision, not one a section"
    assert st.applied[0].cueing.tilt.gain == 0.7 and st.applied[0].drives.max_wheel_speed_rad_s == 70.0
    assert st.cfg == new and st.config_revision == 2 and st.pending_restart == []


def test_live_sections_valid_only_with_a_restart_section_all_wait_for_the_restart():
    base = default_config()
    new = changed(base, **FAST)
    st = Recorder(base)
    publish(st, 2, base, new)
    # the 2.5 ms watchdog at the running 1000 Hz would brake on one late command: not taken live
    assert st.applied == [] and st.cfg == base
    assert sorted(st.pending_restart) == ["rates", "stages"] and st.config_revision == 2
    assert not st.errors


def test_a_refused_revision_changes_nothing_and_is_logged_once():
    base = default_config()
    data = base.model_dump(mode="json")
    st = Recorder(base)
    whole = {**data, "stages": {**data["stages"], "command_timeout_ms": 2.5},
             "drives": {**data["drives"], "max_wheel_speed_rad_s": 70.0}}
    for s in ("stages", "drives"):
        st._take_section({"revision": 2, "section": s, "value": whole[s], "config": whole}, at_start=False)
    assert st.applied == [] and st.cfg == base and st.config_revision == 0 and st.refused_revision == 2
    assert len(st.errors) == 1 and "revision 2" in st.errors[0]
    # a later good revision is taken, and says so
    publish(st, 3, base, changed(base, drives={"max_wheel_speed_rad_s": 70.0}))
    assert st.config_revision == 3 and st.cfg.drives.max_wheel_speed_rad_s == 70.0 and st.refused_revision == -1


def test_a_stage_that_missed_a_revision_is_brought_to_the_next_one_whole():
    """r2 (a lower wheel limit) lost on the way; r3 (a tilt gain) arrives: the stage runs
    r3 as the store has it, r2's change included, never r3's change on top of r1."""
    base = default_config()
    r2 = changed(base, drives={"max_wheel_speed_rad_s": 40.0})
    r3 = changed(r2, cueing={"tilt": {**base.cueing.tilt.model_dump(), "gain": 0.7}})
    st = Recorder(base)
    publish(st, 3, r2, r3)  # only r3's messages (they name cueing alone)
    assert st.cfg == r3 and st.config_revision == 3 and st.cfg.drives.max_wheel_speed_rad_s == 40.0
    publish(st, 2, base, r2)  # r2 late: older, skipped
    assert st.cfg == r3 and len(st.applied) == 1


def test_a_change_refused_by_a_running_stage_comes_in_once_it_can_and_pending_is_exact():
    """r2 (1250 Hz: at restart) and r3 (a 2.5 ms watchdog: valid only at 1250 Hz) while the
    stage runs 1000 Hz: r3's watchdog is not taken live, both are pending; r4 sets the rate
    back to 1000 Hz and the watchdog to 50 ms: nothing is pending any more."""
    base = default_config()
    r2 = changed(base, rates={"control_hz": 1250.0})
    r3 = changed(r2, stages={"command_timeout_ms": 2.5, "ride_through_ms": 2.5})
    st = Recorder(base)
    publish(st, 2, base, r2)
    assert st.pending_restart == ["rates"] and st.cfg == base
    publish(st, 3, r2, r3)
    assert sorted(st.pending_restart) == ["rates", "stages"] and st.cfg == base and st.applied == []
    assert st.config_revision == 3
    publish(st, 4, r3, base)
    assert st.pending_restart == [] and st.cfg == base and st.config_revision == 4


def test_an_older_revision_never_overrides_a_newer_one():
    base = default_config()
    st = Recorder(base)
    newer = changed(base, drives={"max_wheel_speed_rad_s": 70.0})
    publish(st, 5, base, newer)
    publish(st, 4, base, changed(base, drives={"max_wheel_speed_rad_s": 60.0}))
    assert st.cfg.drives.max_wheel_speed_rad_s == 70.0 and st.config_revision == 5 and len(st.applied) == 1


def test_a_message_of_one_section_without_the_set_is_still_taken():
    base = default_config()
    st = Recorder(base)
    value = {**base.model_dump(mode="json")["drives"], "max_wheel_speed_rad_s": 70.0}
    st._take_section({"revision": 2, "section": "drives", "value": value}, at_start=False)
    assert st.cfg.drives.max_wheel_speed_rad_s == 70.0 and len(st.applied) == 1
    with pytest.raises(ValueError, match="config"):
        st._take_section({"revision": 3, "config": [], "section": "drives", "value": value}, at_start=False)


def test_a_revision_that_changes_nothing_here_is_taken_without_a_design_and_a_change_is_checked():
    base = default_config()
    st = Recorder(base)
    asked: list[PlatformConfig] = []

    def refusing(cfg: PlatformConfig) -> list[tuple[str, str]]:  # the design check, refusing all
        asked.append(cfg)
        return [("cueing", "filter design failed: refused by the test")]

    st._drivable_check = lambda at_start: refusing  # type: ignore[method-assign]
    # the api's first revision to a stage that runs the same config (every section, as the
    # stage's query of the current config gets it): taken, nothing designed
    data = base.model_dump(mode="json")
    st._take_changes({s: data[s] for s in SECTIONS}, 1, at_start=False, whole=False)
    assert st.config_revision == 1 and st.refused_revision == -1 and asked == [] and st.applied == []
    # a real change goes through the check, and its refusal leaves everything as it was
    publish(st, 2, base, changed(base, cueing={"tilt": {**base.model_dump(mode="json")["cueing"]["tilt"],
                                                         "gain": 0.5}}))
    assert len(asked) == 1 and st.refused_revision == 2 and st.config_revision == 1 and st.cfg == base
