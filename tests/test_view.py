"""`cellguard view`: a PNG of the cell through the real command, its errors, and the drawing-only decimation."""

import struct

import numpy as np
import pytest
import trimesh

from conftest import TWO_ARM, cellguard
from services.tools.view import DRAW_FACES, decimated, distance_rgb

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = open(path, "rb").read(32)
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR", data[:16]
    return struct.unpack(">II", data[16:24])


def test_view_default_output_is_the_cell_name_in_the_current_folder(tmp_path):
    out = cellguard("view", TWO_ARM, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "two_arm-view.png"
    assert png_size(tmp_path / "two_arm-view.png") == (1000, 850)


def test_view_at_given_joints_with_an_obstacle_pose(tmp_path):
    png = tmp_path / "x.png"
    q5, q10 = "-0.846,-1.22,1.318,-1.669,-1.57,0.0", "0.416,-1.555,2.085,-2.101,-1.57,0.0"
    out = cellguard("view", TWO_ARM, "--joints", f"ur5={q5};ur10={q10}", "--obstacle", "block=0.3,0.6,0.75,0,0,0.38268343,0.92387953",
                    "-o", str(png))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(png)
    w, h = png_size(png)
    assert (w, h) == (1000, 850) and png.stat().st_size > 20_000  # a picture, not an empty frame


@pytest.mark.parametrize("args, message", [
    (["--joints", "ur5=0,0,0,0,0"], "error: --joints ur5: expected 6 numbers, got 5"),
    (["--joints", "ur7=0,0,0,0,0,0"], "error: --joints: no robot 'ur7' in cell two_arm"),
    (["--obstacle", "wall=0,0,0"], "error: --obstacle: no obstacle 'wall' in cell two_arm"),
    (["--obstacle", "block=0,0"], "error: --obstacle block: expected 3 (x,y,z) or 7"),
    (["-o", "/nonexistent-folder/x.png"], "error: cannot write /nonexistent-folder/x.png: folder /nonexistent-folder does not exist"),
    (["-o", "x.jpg"], "error: -o x.jpg: the picture is a PNG"),
])
def test_view_bad_input_is_one_line_and_status_2(tmp_path, args, message):
    out = cellguard("view", TWO_ARM, *args, cwd=tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), lines
    assert not list(tmp_path.glob("*.png")) and not out.stdout


def test_view_of_a_missing_cell(tmp_path):
    out = cellguard("view", str(tmp_path / "none.yaml"), cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "none.yaml" in out.stderr


def test_decimation_for_drawing_keeps_the_outline_and_a_small_mesh_as_it_is():
    ball = trimesh.creation.icosphere(subdivisions=5, radius=0.1)  # 20480 triangles
    v, f = decimated(ball, DRAW_FACES)
    assert 0.3 * DRAW_FACES < len(f) <= DRAW_FACES
    assert f.min() == 0 and f.max() == len(v) - 1  # every vertex used, none missing
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    r = np.linalg.norm(v, axis=1)
    assert r.max() <= 0.1 + 1e-9 and r.min() > 0.08  # still the sphere
    box = trimesh.creation.box(extents=(1, 2, 3))
    v, f = decimated(box, DRAW_FACES)
    assert np.array_equal(v, box.vertices) and np.array_equal(f, box.faces)


def test_distance_colours():
    assert distance_rgb(0.01, 0.02, 0.45)[0] > 0.8 and distance_rgb(0.01, 0.02, 0.45)[1] < 0.2  # red
    assert distance_rgb(0.2, 0.02, 0.45) == (1.0, 0.55, 0.0)  # orange
    assert distance_rgb(0.45, 0.02, 0.45)[1] > 0.6 and distance_rgb(0.45, 0.02, 0.45)[0] < 0.2  # green
