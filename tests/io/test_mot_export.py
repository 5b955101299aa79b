"""``optincam export-mot``: tracklets.csv -> MOTChallenge 2015, against a hand-made example."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io import InputFileError
from optincam.io.mot_export import export_mot, identities_path, read_mot

# written out of order: the export sorts by frame, then id
TRACKLETS = """\
frame,t_s,track_id,x1,y1,x2,y2,score,x_m,y_m
1,0.100000,0,12.5,20,52.5,120.25,0.75,-1.5,3.25
0,0.000000,4,100,50,130,150,0.9,,
0,0.000000,0,10,20,50,120,0.8,-1.25,3
"""
IDENTITIES = """\
frame,t_s,track_id,x1,y1,x2,y2,tag_id,confidence
0,0.000000,0,10,20,50,120,0x0001,0.9
1,0.100000,0,12.5,20,52.5,120.25,0x0001,0.95
0,0.000000,4,100,50,130,150,,0.2
"""
# hand-computed: frame + 1, track_id + 1, x1, y1, x2 - x1, y2 - y1, score, x_m, y_m, -1
MOT = """\
1,1,10,20,40,100,0.8,-1.25,3,-1
1,5,100,50,30,100,0.9,-1,-1,-1
2,1,12.5,20,40,100.25,0.75,-1.5,3.25,-1
"""
SIDECAR = """\
frame,id,track_id,revealed,tag_id,confidence
1,1,0,1,0x0001,0.9000
1,5,4,0,,0.2000
2,1,0,1,0x0001,0.9500
"""


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "tracklets.csv").write_text(TRACKLETS)
    (d / "identities.csv").write_text(IDENTITIES)
    return d


def test_export_matches_the_hand_computed_lines_and_reads_back(tmp_path, run_dir, capsys):
    out = tmp_path / "mot" / "run.txt"
    assert main(["export-mot", str(run_dir), str(out), "--identities"]) == 0
    assert "3 MOTChallenge 2015 lines" in capsys.readouterr().out
    assert out.read_text() == MOT
    assert identities_path(out) == tmp_path / "mot" / "run.identities.csv"
    assert identities_path(out).read_text() == SIDECAR
    m = read_mot(out)
    assert m.frame.tolist() == [1, 1, 2] and m.id.tolist() == [1, 5, 1]
    np.testing.assert_allclose(m.box, [[10, 20, 40, 100], [100, 50, 30, 100],
                                       [12.5, 20, 40, 100.25]])
    # the round trip: MOT boxes back to tracklets' x1, y1, x2, y2
    np.testing.assert_allclose(m.box[:, :2] + m.box[:, 2:], [[50, 120], [130, 150],
                                                             [52.5, 120.25]])
    assert m.conf.tolist() == [0.8, 0.9, 0.75]
    np.testing.assert_allclose(m.xyz, [[-1.25, 3, -1], [-1, -1, -1], [-1.5, 3.25, -1]])


def test_without_identities_no_sidecar_and_errors(tmp_path, run_dir):
    out, side, n = export_mot(run_dir, tmp_path / "plain.txt")
    assert side is None and n == 3 and out.read_text() == MOT
    assert not identities_path(out).exists()
    (run_dir / "identities.csv").unlink()
    with pytest.raises(InputFileError, match="identities.csv"):
        export_mot(run_dir, tmp_path / "x.txt", identities=True)
    with pytest.raises(InputFileError, match="tracklets.csv"):
        export_mot(tmp_path / "nothing", tmp_path / "y.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1,2,3\n")
    with pytest.raises(InputFileError, match=r"bad.txt:1: 3 fields"):
        read_mot(bad)
