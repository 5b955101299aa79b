"""Readers and writers of the spec's tables: round trips and every kind of bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from optincam.io import (
    Detections,
    Frames,
    GroundTruth,
    Identities,
    InputFileError,
    TagTracks,
    Tracklets,
    UwbReadings,
)

UWB_HEADER = "t_s,tag_id,range_m,azimuth_deg,elevation_deg"


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("rows, where, what", [
    ("0.0,A,3,10,-5\n0.1,A,3,10,200\n", 3, "elevation_deg"),
    ("0.0,A,3,720,5\n", 2, "azimuth_deg"),
])
def test_uwb_rejects_impossible_angles(tmp_path, rows, where, what):
    p = write(tmp_path, "uwb.csv", UWB_HEADER + "\n" + rows)
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == where and what in str(e.value) and "degrees" in str(e.value)


def test_uwb_rejects_several_anchors_and_a_text_cell_among_numbers(tmp_path):
    """One anchor per recording (its pose is the calibration's): several are refused, not
    merged; a feature column with a stray text cell names that cell's line (not a
    missing feature later)."""
    p = write(tmp_path, "uwb.csv", UWB_HEADER + ",anchor_id\n0.0,A,3,1,2,a1\n"
              "0.1,A,3,1,2,a1\n0.2,A,3,1,2,a2\n")
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == 4 and "anchor_id" in str(e.value) and "2 anchors" in str(e.value)
    p = write(tmp_path, "uwb2.csv", UWB_HEADER + ",cir_peak\n0.0,A,3,1,2,0.5\n"
              "0.1,A,3,1,2,abc\n0.2,A,3,1,2,\n")
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == 3 and "cir_peak" in str(e.value) and "'abc'" in str(e.value)


def test_uwb_reads_degrees_range_only_failed_and_keeps_extra_columns(tmp_path):
    p = write(tmp_path, "uwb.csv", UWB_HEADER + ",snr_db,note,nlos\n"
              "0.2,A,3.0,10,-5,20.5,x,0\n"
              "0.0,B,4.0,,,18,y,1\n"
              "0.4,A,,,,,z,\n")
    u = UwbReadings.from_csv(p)
    assert len(u) == 3
    np.testing.assert_allclose(u.azimuth_rad[0], np.deg2rad(10))
    assert u.range_only.tolist() == [False, True, False]
    assert u.failed.tolist() == [False, False, True]
    assert "snr_db" in u.features and "note" in u.extra
    assert u.extra["note"].tolist() == ["x", "y", "z"]
    assert u.anchor_id.tolist() == ["0", "0", "0"]
    np.testing.assert_array_equal(u.nlos_true[:2], [0, 1])
    assert np.isnan(u.nlos_true[2])
    # round trip keeps everything, including the unknown columns
    out = u.to_csv(tmp_path / "out.csv")
    v = UwbReadings.from_csv(out)
    np.testing.assert_allclose(v.azimuth_rad, u.azimuth_rad, atol=1e-5, equal_nan=True)
    assert v.extra["note"].tolist() == ["x", "y", "z"]
    np.testing.assert_allclose(v.features["snr_db"], u.features["snr_db"], equal_nan=True)
    assert v.tag_id.tolist() == ["A", "B", "A"]
    assert v.sorted_by_time().t_s.tolist() == [0.0, 0.2, 0.4]


@pytest.mark.parametrize("text, line, fragment", [
    ("", None, "empty file"),
    ("\n\n", None, "empty file"),
    ("t_s,tag_id,range_m,azimuth_deg\n0,A,1,2\n", 1, "missing required column 'elevation_deg'"),
    (UWB_HEADER + "\n", 1, "no UWB reading rows"),
    (UWB_HEADER + "\n0,A,1,2,3\n0.1,A,abc,2,3\n", 3, "'abc' is not a number"),
    (UWB_HEADER + "\n0,A,1,2,3\nnan,A,1,2,3\n", 3, "finite number is required"),
    (UWB_HEADER + "\n0,A,1,2,3\n,A,1,2,3\n", 3, "column 't_s': empty"),
    (UWB_HEADER + "\n0,,1,2,3\n", 2, "column 'tag_id': empty"),
    (UWB_HEADER + "\n0,A,-1,2,3\n", 2, "negative range"),
    (UWB_HEADER + "\n0,A,1,2\n", 2, "row has 4 fields"),
    (UWB_HEADER + ",nlos\n0,A,1,2,3,0.5\n", 2, "'nlos': must be 0 or 1"),
])
def test_uwb_bad_files_name_file_line_and_problem(tmp_path, text, line, fragment):
    p = write(tmp_path, "uwb.csv", text)
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == line
    assert fragment in str(e.value)
    assert str(p) in str(e.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        UwbReadings.from_csv(tmp_path / "nope.csv")


def test_binary_file_is_a_clear_error(tmp_path):
    p = tmp_path / "uwb.csv"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(InputFileError):
        UwbReadings.from_csv(p)


def test_frames_must_strictly_increase(tmp_path):
    ok = Frames.from_csv(write(tmp_path, "f.csv", "frame,t_s\n0,0.0\n1,0.1\n2,0.2\n"))
    assert ok.fps == pytest.approx(10.0)
    np.testing.assert_allclose(ok.time_of(np.array([2, 0, 7])), [0.2, 0.0, np.nan])
    with pytest.raises(InputFileError) as e:
        Frames.from_csv(write(tmp_path, "g.csv", "frame,t_s\n0,0.0\n1,0.1\n2,0.1\n"))
    assert e.value.line == 4 and "t_s" in str(e.value) and "strictly increasing" in str(e.value)
    with pytest.raises(InputFileError, match="'frame': not strictly increasing"):
        Frames.from_csv(write(tmp_path, "h.csv", "frame,t_s\n0,0.0\n0,0.1\n"))
    with pytest.raises(InputFileError, match="not an integer"):
        Frames.from_csv(write(tmp_path, "i.csv", "frame,t_s\n0.5,0.0\n"))
    # frame i is row i: counting from 1, or a gap (a dropped row), is refused
    for name, text, line in (("j.csv", "frame,t_s\n1,0.0\n2,0.1\n", 2),
                             ("k.csv", "frame,t_s\n0,0.0\n1,0.1\n3,0.3\n", 4)):
        with pytest.raises(InputFileError, match="frames count from 0") as e:
            Frames.from_csv(write(tmp_path, name, text))
        assert e.value.line == line


def test_detections_unknown_class_and_bad_box(tmp_path):
    head = "frame,class,x1,y1,x2,y2,score\n"
    d = Detections.from_csv(write(tmp_path, "d.csv", head + "0,person,1,2,30,80,0.9\n"
                                  "0,head,5,2,15,12,0.8\n"))
    assert d.is_head.tolist() == [False, True]
    empty = Detections.from_csv(write(tmp_path, "e.csv", head))
    assert len(empty) == 0 and empty.xyxy.shape == (0, 4)
    with pytest.raises(InputFileError) as e:
        Detections.from_csv(write(tmp_path, "f.csv", head + "0,person,1,2,3,4,0.9\n"
                                  "1,car,1,2,3,4,0.9\n"))
    assert e.value.line == 3 and "unknown detection class 'car'" in str(e.value)
    with pytest.raises(InputFileError, match="x2 < x1"):
        Detections.from_csv(write(tmp_path, "g.csv", head + "0,person,10,2,3,4,0.9\n"))


def test_gt_round_trip_and_optional_visible(tmp_path):
    p = write(tmp_path, "gt.csv", "frame,person_id,x1,y1,x2,y2,tag_id,world_x_m,world_y_m\n"
              "0,p1,1,2,3,4,tag0,1.5,2.5\n0,p2,5,6,7,8,,3,4\n")
    g = GroundTruth.from_csv(p)
    assert g.tag_id.tolist() == ["tag0", ""]
    np.testing.assert_array_equal(g.visible, [1, 1])
    g2 = GroundTruth.from_csv(g.to_csv(tmp_path / "gt2.csv"))
    np.testing.assert_allclose(g2.xy_world_m, g.xy_world_m)
    assert g2.person_id.tolist() == ["p1", "p2"]


def test_run_outputs_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    n = 5
    a = rng.normal(size=(n, 2, 2))
    cov = a @ a.transpose(0, 2, 1)
    tt = TagTracks(t_s=np.arange(n) * 0.2, tag_id=["t"] * n, xyz_world_m=rng.normal(size=(n, 3)),
                   cov_xy_m2=cov, nlos=[0, 1, 0, 0, 1], extra={"used": np.ones(n)})
    tt2 = TagTracks.from_csv(tt.to_csv(tmp_path / "tag_tracks.csv"))
    np.testing.assert_allclose(tt2.cov_xy_m2, cov, rtol=1e-5)
    assert tt2.nlos.tolist() == [0, 1, 0, 0, 1] and "used" in tt2.extra
    # a reading without a state: empty state cells, read back as such
    xyz = tt.xyz_world_m.copy()
    xyz[1] = np.nan
    cov_n = cov.copy()
    cov_n[1] = np.nan
    tt3 = TagTracks.from_csv(TagTracks(tt.t_s, tt.tag_id, xyz, cov_n, tt.nlos).to_csv(
        tmp_path / "stateless.csv"))
    assert tt3.has_state.tolist() == [True, False, True, True, True]
    assert len(tt3.with_state()) == 4
    assert (tmp_path / "stateless.csv").read_text().splitlines()[2].split(",")[2:8] == [""] * 6

    xy = rng.normal(size=(n, 2))
    xy[2] = np.nan
    tr = Tracklets(frame=np.arange(n), t_s=np.arange(n) * 0.1, track_id=[3] * n,
                   xyxy=np.tile([1.0, 2, 30, 90], (n, 1)), score=np.full(n, 0.9), xy_world_m=xy)
    assert tr.ground_method.tolist() == ["foot", "foot", "none", "foot", "foot"]
    tr2 = Tracklets.from_csv(tr.to_csv(tmp_path / "tracklets.csv"))
    np.testing.assert_allclose(tr2.xy_world_m, xy, atol=1e-4, equal_nan=True)
    assert tr2.ground_method.tolist() == tr.ground_method.tolist()

    ids = Identities(frame=[0, 0], t_s=[0, 0], track_id=[1, 2], xyxy=np.ones((2, 4)),
                     tag_id=["tag0", ""], confidence=[0.9, 0.0])
    ids2 = Identities.from_csv(ids.to_csv(tmp_path / "identities.csv"))
    assert ids2.revealed.tolist() == [True, False]


def test_spec_minimal_tracklets_file_reads(tmp_path):
    # A file written by another program, with only the spec's columns.
    p = write(tmp_path, "tracklets.csv", "frame,t_s,track_id,x1,y1,x2,y2,score,x_m,y_m\n"
              "0,0.0,1,1,2,3,4,0.5,,\n0,0.0,2,1,2,3,4,0.5,1.0,2.0\n")
    t = Tracklets.from_csv(p)
    assert t.ground_method.tolist() == ["none", "foot"]
    assert np.isnan(t.head_xyxy).all()


def test_select_and_concat_keep_columns_aligned():
    u = UwbReadings(t_s=[0.0, 1.0, 2.0], tag_id=["a", "b", "a"], range_m=[1.0, 2.0, 3.0],
                    azimuth_rad=[0.0, 0.1, 0.2], elevation_rad=[0.0, 0.0, 0.0],
                    features={"snr_db": np.array([1.0, 2.0, 3.0])})
    s = u.select(u.tag_id == "a")
    assert s.range_m.tolist() == [1.0, 3.0] and s.features["snr_db"].tolist() == [1.0, 3.0]
    c = UwbReadings.concat([s, u.select(slice(1, 2))])
    assert c.tag_id.tolist() == ["a", "a", "b"] and c.features["snr_db"].tolist() == [1, 3, 2]
    with pytest.raises(ValueError, match="rows"):
        UwbReadings(t_s=[0.0], tag_id=["a", "b"], range_m=[1.0], azimuth_rad=[0.0],
                    elevation_rad=[0.0])


def test_writer_is_atomic_on_failure(tmp_path):
    p = tmp_path / "identities.csv"
    p.write_text("precious\n")
    from optincam.io.csvio import write_csv_columns

    class Boom:
        def __len__(self):
            return 1

    with pytest.raises(TypeError):
        write_csv_columns(p, {"a": np.array([1.0]), "b": Boom()})  # type: ignore[dict-item]
    assert p.read_text() == "precious\n"
    assert [q.name for q in tmp_path.iterdir()] == ["identities.csv"]


def test_a_tag_track_row_with_part_of_a_state_is_refused(tmp_path):
    """A row has a whole state or none: one with a position and no covariance (or an
    infinite cell) is refused naming its line and the empty cells."""
    p = tmp_path / "tag_tracks.csv"
    head = "t_s,tag_id,x_m,y_m,z_m,cov_xx,cov_xy,cov_yy,nlos\n"
    p.write_text(head + "0.0,a,1,2,1,0.1,0,0.1,0\n0.2,a,1,2,1,,,,0\n")
    with pytest.raises(InputFileError, match=r"tag_tracks.csv:3: .*cov_xx, cov_xy, cov_yy") as e:
        TagTracks.from_csv(p)
    assert "tag_tracks.csv" in str(e.value)
    p.write_text(head + "0.0,a,1,2,inf,0.1,0,0.1,0\n")
    with pytest.raises(InputFileError, match=r"tag_tracks.csv:2: .*z_m"):
        TagTracks.from_csv(p)
    # a state without a height (a tracker in the plane) is a state
    p.write_text(head + "0.0,a,1,2,,0.1,0,0.1,0\n")
    assert TagTracks.from_csv(p).has_state.tolist() == [True]
