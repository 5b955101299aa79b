"""Run configuration: defaults, partial files, typos rejected."""

from __future__ import annotations

import json

import pytest

from optincam.config import RunConfig, from_dict, to_dict
from optincam.io.errors import InputFileError


def test_round_trip_of_defaults():
    d = to_dict(RunConfig())
    assert set(d) == {"uwb", "person_tracking", "appearance", "ground", "matching", "masking",
                      "online", "matcher", "identify", "detect_every"}
    assert from_dict(RunConfig, json.loads(json.dumps(d))) == RunConfig()


def test_live_config_round_trips_and_rejects_bad_values():
    from optincam.config import LiveConfig

    d = to_dict(LiveConfig(tick_s=0.5))
    assert from_dict(LiveConfig, json.loads(json.dumps(d))) == LiveConfig(tick_s=0.5)
    for bad in ({"tick_s": 0.0}, {"history_s": float("nan")}, {"queue_s": -1.0},
                {"tick_s": 40.0, "history_s": 30.0}):
        with pytest.raises(ValueError):
            LiveConfig(**bad)
    with pytest.raises(ValueError, match="detect_every"):
        RunConfig(detect_every=0)


def test_partial_file_changes_only_what_it_names(tmp_path):
    p = tmp_path / "config.json"
    p.write_text(json.dumps({"online": {"delay_s": 0.5}, "masking": {"dilate_px": 9}}))
    c = RunConfig.from_json(p)
    assert c.online.delay_s == 0.5 and c.masking.dilate_px == 9
    assert c.uwb == RunConfig().uwb


def test_unknown_key_is_an_error_naming_the_file_and_key(tmp_path):
    p = tmp_path / "config.json"
    p.write_text(json.dumps({"online": {"delay": 0.5}}))
    with pytest.raises(InputFileError) as e:
        RunConfig.from_json(p)
    assert "online" in str(e.value) and "delay" in str(e.value) and str(p) in str(e.value)
    p.write_text("{not json")
    with pytest.raises(InputFileError, match="invalid JSON"):
        RunConfig.from_json(p)


def test_online_runs_track_with_the_online_contest_margin():
    from optincam.config import OnlineConfig
    from optincam.pipeline import person_tracker_config

    cfg = RunConfig(online=OnlineConfig(delay_s=0.5, contest_margin=3.0))
    off = person_tracker_config(cfg, online=False)
    on = person_tracker_config(cfg, online=True)
    assert off.kalman.contest_margin == cfg.person_tracking.kalman.contest_margin
    assert on.kalman.contest_margin == 3.0
    assert (on.backfill, on.causal_delay_s) == (False, 0.5)
    assert off.backfill
    with pytest.raises(ValueError, match="contest_margin"):
        OnlineConfig(contest_margin=-1.0)


def test_online_runs_track_with_the_online_rescue_gate():
    from optincam.config import OnlineConfig
    from optincam.pipeline import person_tracker_config

    cfg = RunConfig(online=OnlineConfig(rescue_gate_chi2=16.3))
    assert person_tracker_config(cfg, online=False).kalman.rescue_gate_chi2 is None
    assert person_tracker_config(cfg, online=True).kalman.rescue_gate_chi2 == 16.3
    assert person_tracker_config(RunConfig(), online=True).kalman.rescue_gate_chi2 is None
    with pytest.raises(ValueError, match="rescue_gate_chi2"):
        OnlineConfig(rescue_gate_chi2=-1.0)


def test_an_online_delay_is_at_most_half_the_window(tmp_path):
    """Frame t is judged from the window ending delay_s after it: a delay near the window
    would leave the frame almost none of its past (everyone masked, silently). The window
    is the one the run uses: ``online.window_s``, or without it the matcher's."""
    from dataclasses import replace

    from optincam.config import OnlineConfig
    from optincam.matching.matcher import MatchingConfig

    assert RunConfig(online=OnlineConfig(delay_s=10.0)).online.window_s == 20.0  # half: fine
    with pytest.raises(ValueError, match="online window"):
        RunConfig(online=OnlineConfig(delay_s=10.5))
    assert RunConfig(online=OnlineConfig(delay_s=15.0, window_s=30.0)).online.delay_s == 15.0
    with pytest.raises(ValueError, match="window_s"):
        OnlineConfig(window_s=0.0)
    no_window = OnlineConfig(window_s=None, delay_s=8.0)
    with pytest.raises(ValueError, match="15 s"):  # the matcher's default window
        RunConfig(online=no_window)
    wide = RunConfig(online=no_window, matching=MatchingConfig(online_window_s=16.0))
    with pytest.raises(ValueError, match="online window"):  # replace checks again
        replace(wide, online=replace(wide.online, delay_s=8.5))
    p = tmp_path / "config.json"
    p.write_text(json.dumps({"online": {"delay_s": 12.0}}))
    with pytest.raises(InputFileError, match="online window"):
        RunConfig.from_json(p)
