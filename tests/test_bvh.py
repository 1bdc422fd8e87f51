"""BVH reader and writer on small inline files: layouts, oddities, exact round trips, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap_archive.bvh import (
    MAX_DEPTH,
    MAX_HIERARCHY_CHARS,
    MAX_JOINTS,
    hierarchy_text,
    parse_bvh_text,
    read_bvh,
    read_hierarchy,
    write_bvh,
)
from mocap_archive.clip import Clip
from mocap_archive.errors import BVHParseError

TWO_JOINTS = """HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT B
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: .0083333
1 2 3 90 0 0 0 90 0
0 0 0 0 0 0 0 0 0
"""

# two roots; odd channel orders; a 6-channel non-root joint; a leaf JOINT without End Site;
# braces glued to names; tabs, double spaces and scientific notation everywhere
ODD = (
    "hierarchy\n"
    "root Hips {\n"
    "\toffset 1.87007e-05 -0 3\n"
    "\tCHANNELS 4 Yrotation Zposition xrotation Xposition\n"
    "\tJOINT Left Leg{\n"
    "\t\tOFFSET 0 -1 0\n"
    "\t\tCHANNELS 6 Zrotation Yposition Xrotation Zposition Yrotation Xposition\n"
    "\t\tJOINT Foot\n"
    "\t\t{ OFFSET 0 -2 0 }\n"
    "\t}\n"
    "}\n"
    "ROOT Prop\n"
    "{\n"
    "  OFFSET 5 5 5\n"
    "  CHANNELS 1 Zrotation\n"
    "  End Site { OFFSET 1 0 0 }\n"
    "}\n"
    "MOTION\n"
    "Frames:\t3\n"
    "Frame Time:\t1\n"
    " 1.5e+01  -0.0\t2 3  4 5 6 7 8 9 10 \n"
    "\n"
    "3.14654e-15 1E-3 -2.5E+2 .5 -.25 5. 0 0 0 0 0\n"
    "1 2 3 4 5 6 7 8 9 10 11 12"
)
ODD_OK = ODD.replace(" 12", "")


def parse(text: str, name: str = "t.bvh") -> Clip:
    return parse_bvh_text(text.encode(), name)


def assert_same(a: Clip, b: Clip) -> None:
    assert a.skeleton.names == b.skeleton.names
    assert a.skeleton.channels == b.skeleton.channels
    np.testing.assert_array_equal(a.skeleton.parents, b.skeleton.parents)
    assert a.skeleton.offsets.tobytes() == b.skeleton.offsets.tobytes()
    np.testing.assert_array_equal(a.skeleton.end_site, b.skeleton.end_site)
    assert a.skeleton.fingerprint == b.skeleton.fingerprint
    assert a.motion.shape == b.motion.shape
    assert a.motion.tobytes() == b.motion.tobytes()
    assert a.frame_time_text == b.frame_time_text
    assert a.frame_time == b.frame_time


def error_of(text: str | bytes) -> BVHParseError:
    data = text.encode() if isinstance(text, str) else text
    with pytest.raises(BVHParseError) as info:
        parse_bvh_text(data, "bad.bvh")
    assert info.value.path == "bad.bvh"
    return info.value


def test_two_joint_layout_and_world_positions():
    clip = parse(TWO_JOINTS)
    sk = clip.skeleton
    assert sk.names == ("A", "B", "B/End Site")
    assert sk.parents.tolist() == [-1, 0, 1]
    assert sk.end_site.tolist() == [False, False, True]
    assert sk.channels[2] == ()
    assert clip.frame_time_text == ".0083333" and clip.frame_time == 0.0083333
    assert clip.motion.shape == (2, 9) and clip.warnings == []
    pos = clip.world_positions()
    # frame 0: root at (1,2,3) turned 90 deg about Z, so B's (0,10,0) points along -X;
    # B turned 90 deg about X sends the End Site's (0,5,0) to +Z, which Rz(90) leaves alone
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [-9, 2, 3], [-9, 2, 8]], atol=1e-12)
    np.testing.assert_allclose(pos[1], [[0, 0, 0], [0, 10, 0], [0, 15, 0]], atol=1e-12)


def test_odd_layout():
    clip = parse(ODD_OK)
    sk = clip.skeleton
    assert sk.names == ("Hips", "Left Leg", "Foot", "Prop", "Prop/End Site")
    assert sk.parents.tolist() == [-1, 0, 1, -1, 3]
    assert sk.roots.tolist() == [0, 3]
    assert sk.channels[0] == ("Yrotation", "Zposition", "Xrotation", "Xposition")
    assert sk.channels[1] == ("Zrotation", "Yposition", "Xrotation", "Zposition", "Yrotation", "Xposition")
    assert sk.channels[2] == () and not sk.end_site[2]  # leaf JOINT without End Site
    assert sk.offsets[0].tolist() == [1.87007e-05, 0.0, 3.0]
    assert np.signbit(sk.offsets[0, 1])  # "-0" keeps its sign
    assert clip.frame_time_text == "1"
    assert clip.motion.shape == (3, 11)  # the declared 3 frames, blank line skipped
    assert clip.motion[0, :3].tolist() == [15.0, -0.0, 2.0] and np.signbit(clip.motion[0, 1])
    assert clip.motion[1, :6].tolist() == [3.14654e-15, 1e-3, -250.0, 0.5, -0.25, 5.0]


def test_odd_extra_value_in_last_row_is_an_error():
    err = error_of(ODD)  # the last row holds 12 values for 11 channels
    assert err.line == 24 and "12 values, expected 11" in err.reason


def test_position_channels_replace_offsets():
    t = parse(ODD_OK).local_translations()
    assert t[0, 0].tolist() == [3.0, -0.0, -0.0]  # Xposition, offset Y, Zposition
    assert np.signbit(t[0, 0, 1:]).all()
    assert t[0, 1].tolist() == [9.0, 5.0, 7.0]


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_line_endings(newline):
    plain = parse(TWO_JOINTS)
    other = parse(TWO_JOINTS.replace("\n", newline))
    assert_same(plain, other)
    mixed = parse(TWO_JOINTS.replace("\n", "\r\n", 5).rstrip("\n"))  # mixed, no final newline
    assert_same(plain, mixed)
    err = error_of(TWO_JOINTS.replace("\n", newline).replace(" 90 0 0 0 90 0", " 90 0 0 0 90"))
    assert err.line == 19


def test_extra_rows_warn_and_are_ignored():
    text = TWO_JOINTS + "9 9 9 9 9 9 9 9 9\n1 1\n--- readme ---\n"
    clip = parse(text, "dir/walk.bvh")
    assert clip.num_frames == 2
    assert_same(clip, parse(TWO_JOINTS))
    assert clip.warnings == ["walk.bvh: 5 motion rows, 2 declared; extra rows ignored"]


def test_uniform_leading_and_trailing_spaces():
    rows = TWO_JOINTS.split("Frame Time: .0083333\n")
    for pad in ("{} ", " {}", " {} "):
        body = "".join(pad.format(r) + "\n" for r in rows[1].splitlines())
        assert_same(parse(rows[0] + "Frame Time: .0083333\n" + body), parse(TWO_JOINTS))


def test_a_value_where_other_rows_have_a_blank_is_an_error():
    text = TWO_JOINTS.replace(" 90 0\n", " 90 0 \n").replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 0 0 7")
    err = error_of(text)
    assert err.line == 20 and "10 values" in err.reason


def test_values_are_exact():
    tokens = ["0.1", "-0.0", "1e-320", "123456789.123456789", "2.2250738585072014e-308",
              "9007199254740993", "0.30000000000000004", "-1.7976931348623157e308", "5E-324"]
    head = TWO_JOINTS.split("MOTION")[0]
    text = head + "MOTION\nFrames: 1\nFrame Time: 0.5\n" + " ".join(tokens) + "\n"
    clip = parse(text)
    assert clip.motion[0].tobytes() == np.array([float(t) for t in tokens]).tobytes()


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=9, max_size=9 * 5).filter(lambda v: len(v) % 9 == 0),
       st.sampled_from(["%r", "%.17g", "%.6e", "%.3f", "%g"]))
def test_parse_matches_python_float(values, fmt):
    head = TWO_JOINTS.split("MOTION")[0]
    rows = [" ".join(fmt % v for v in values[i:i + 9]) for i in range(0, len(values), 9)]
    text = head + f"MOTION\nFrames: {len(rows)}\nFrame Time: 0.5\n" + "\n".join(rows) + "\n"
    expected = np.array([[float(t) for t in r.split()] for r in rows])
    assert parse(text).motion.tobytes() == expected.tobytes()
    clip = parse(text)
    assert_same(clip, parse_bvh_text(write_bvh(clip, None).encode(), "again.bvh"))


@pytest.mark.parametrize("text", [TWO_JOINTS, ODD_OK])
def test_round_trip_exact(text, tmp_path):
    first = parse(text)
    out = tmp_path / "out.bvh"
    assert write_bvh(first, out) is None
    written = out.read_bytes()
    assert b"\r" not in written and b"\n\t" in written
    second = read_bvh(out)
    assert_same(first, second)
    assert second.source == str(out)
    assert_same(first, read_bvh(written, name="x"))


def test_writer_digits():
    clip = parse(TWO_JOINTS)
    text = write_bvh(clip, None)
    assert text.splitlines()[-2] == "1 2 3 90 0 0 0 90 0"
    clip.motion[0, 0] = 1 / 3
    assert "0.3333333333333333 " in write_bvh(clip, None)  # 16 digits are enough here
    assert "0.333 " in write_bvh(clip, None, precision=3)
    assert "Frame Time: .0083333\n" in text


def test_writer_gives_each_value_its_own_shortest_digits():
    """One value that needs 17 digits no longer drags every other value to 17 digits."""
    clip = parse(TWO_JOINTS)
    clip.motion[0, :3] = [1e-4, 0.1 + 0.2, -0.0]
    rows = write_bvh(clip, None).splitlines()[-2:]
    assert rows == ["0.0001 0.30000000000000004 -0 90 0 0 0 90 0", "0 0 0 0 0 0 0 0 0"]
    assert_same(clip, parse(write_bvh(clip, None)))


def test_utf8_bom_before_hierarchy():
    bom = parse_bvh_text(b"\xef\xbb\xbf" + TWO_JOINTS.encode(), "bom.bvh")
    assert_same(parse(TWO_JOINTS), bom)


@pytest.mark.parametrize("label", ["LeftToeBase_End", "headSite", "ltoes", "Site"])
def test_end_site_written_with_a_name(label):
    text = TWO_JOINTS.replace("End Site", f"End {label}")
    clip = parse(text)
    assert clip.skeleton.names[-1] == "B/End Site" and clip.skeleton.end_site[-1]
    assert_same(parse(TWO_JOINTS), clip)


def test_end_without_site_or_name_is_an_error():
    err = error_of(TWO_JOINTS.replace("End Site", "End"))
    assert "expected 'Site' or a name after 'End'" in err.reason and err.line == 10


def test_joint_count_past_the_limit_is_refused_at_its_line():
    """A hierarchy of MAX_JOINTS sibling joints plus a root: refused at the joint past the
    limit, before the rest of the file costs anything."""
    inner = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n}}\n" for i in range(MAX_JOINTS))
    text = "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n" + inner + "}\n"
    err = error_of(text)
    assert f"more than {MAX_JOINTS:,} joints" in err.reason
    assert err.line == 6 + 4 * (MAX_JOINTS - 1)  # the JOINT line of the last one


def test_hierarchy_past_the_size_limit_is_refused_before_tokenising():
    filler = "  " + "x" * 70 + "\n"  # a long blank-ish hierarchy: no joint limit reached
    text = "HIERARCHY\n" + filler * (MAX_HIERARCHY_CHARS // len(filler) + 2)
    err = error_of(text + "MOTION\nFrames: 1\nFrame Time: 1\n0\n")
    assert "longer than" in err.reason and err.line == text[:MAX_HIERARCHY_CHARS].count("\n") + 1


def test_hierarchy_text_round_trip():
    sk = parse(ODD_OK).skeleton
    text = hierarchy_text(sk)
    assert text.startswith("HIERARCHY\nROOT Hips\n{\n\tOFFSET 1.87007e-05 -0 3\n")
    back = read_hierarchy(text)
    assert back.fingerprint == sk.fingerprint
    assert hierarchy_text(back) == text


ERRORS = [
    ("", 1, "empty file"),
    ("\n  \n", 1, "empty file"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", 1, "expected 'HIERARCHY'"),
    (TWO_JOINTS[:TWO_JOINTS.index("End Site")], 10, "file ends inside JOINT 'B'"),
    (TWO_JOINTS.split("MOTION")[0], 15, "no MOTION section"),
    (TWO_JOINTS.replace("JOINT B", "JOINT A"), 6, "duplicate joint name 'A' (first at line 2)"),
    (TWO_JOINTS.replace("CHANNELS 3", "CHANNELS 2"), 9, "declares 2 channels but lists 3"),
    (TWO_JOINTS.replace("CHANNELS 6", "CHANNELS 7"), 5, "declares 7 channels but lists 6"),
    (TWO_JOINTS.replace("Zrotation Xrotation Yrotation\n", "Zrotation Zrotation Yrotation\n", 1), 5,
     "repeats a channel"),
    (TWO_JOINTS.replace("Yrotation\n", "Wrotation\n", 1), 5, "declares 6 channels but lists 5"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), 8, "expected a number"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 nan 0"), 8, "expected a number"),
    (TWO_JOINTS.replace("    OFFSET 0 10 0\n", ""), 13, "'B' has no OFFSET"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 1_0 0"), 8, "expected a number"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 \u0661\u0660 0"), 8, "expected a number"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 1e999 0"), 8, "non-finite value '1e999'"),
    (TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 10"), 9, "expected a number in OFFSET of 'B', found 'CHANNELS'"),
    (TWO_JOINTS.replace("JOINT B", "JOINT\nB"), 6, "JOINT without a name"),
    (TWO_JOINTS[: TWO_JOINTS.index("OFFSET 0 5 0")], 12, "file ends inside End Site 'B/End Site' (opened at line 10)"),
    (TWO_JOINTS.replace("Frames: 2", "Frames: two"), 17, "not a whole number"),
    (TWO_JOINTS.replace("Frames: 2", "Frames: 0"), 18, "no frames"),
    (TWO_JOINTS.replace("Frame Time: .0083333", "Frame Time: 0"), 18, "finite number > 0"),
    (TWO_JOINTS.replace("Frame Time: .0083333", "Frame Time: -1"), 18, "finite number > 0"),
    (TWO_JOINTS.replace("Frame Time: .0083333", "Frame Time: inf"), 18, "finite number > 0"),
    (TWO_JOINTS.replace("Frame Time: .0083333", "Frame Rate: 30"), 18, "expected 'Frame Time:'"),
    (TWO_JOINTS.replace("Frames: 2", "Frames: 3"), 21, "2 motion rows, 3 declared"),
    (TWO_JOINTS.replace(" 90 0\n", " 90\n"), 19, "8 values, expected 9"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 0 0 0"), 20, "10 values, expected 9"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 x 0 0 0 0"), 20, "not a number: 'x'"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 NaN 0 0 0 0 0 0"), 20, "non-finite value 'NaN'"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 -inf 0 0 0 0 0 0"), 20, "non-finite value '-inf'"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 1e999 0 0 0 0 0 0"), 20, "overflows"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 1_0 0 0 0 0 0 0"), 20, "not a number: '1_0'"),
    (TWO_JOINTS.replace("0 0 0 0 0 0 0 0 0", "0 0 NA 0 0 0 0 0 0"), 20, "not a number: 'NA'"),
    (TWO_JOINTS.encode().replace(b"1 2 3 90", b"1 \xff\xfe 3 90"), 19, "not a number"),
]


@pytest.mark.parametrize(("text", "line", "reason"), ERRORS)
def test_errors_name_their_line(text, line, reason):
    err = error_of(text)
    assert reason in err.reason
    assert err.line == line
    assert str(err).startswith(f"bad.bvh:{line}: ")


def test_motion_line_found_after_a_long_hierarchy():
    """Joint names holding the word 'motion' are no MOTION line, however far it is."""
    joints = 2000
    inner = "".join(f"JOINT motion{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Xrotation\n}}\n" for i in range(joints))
    text = "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n" + inner + "}\n"
    clip = parse_bvh_text(f"{text} \tMotion \r\nFrames: 1\nFrame Time: 0.1\n{' 0' * (joints + 1)}\n".encode(), None)
    assert clip.skeleton.names[-1] == f"motion{joints - 1}"
    assert clip.motion.shape == (1, joints + 1)


def test_deep_nesting_is_a_parse_error_not_a_recursion_error():
    depth = 5000
    text = "HIERARCHY\n" + "".join(f"{'ROOT' if i == 0 else 'JOINT'} j{i}\n{{\nOFFSET 0 0 0\n" for i in range(depth))
    err = error_of(text)
    assert "file ends inside JOINT 'j999'" in error_of(text[: text.index("JOINT j1000")]).reason
    assert f"more than {MAX_DEPTH:,} levels deep" in err.reason
    assert err.line == 2 + 3 * (MAX_DEPTH + 1)  # the JOINT line of j1001


def test_writer_refuses_what_bvh_cannot_hold():
    clip = parse(TWO_JOINTS)
    with pytest.raises(ValueError):
        write_bvh(clip, None, precision=0)
    clip.motion[0, 0] = np.nan
    with pytest.raises(ValueError):
        write_bvh(clip, None)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_damaged_input_raises_only_parse_errors(data):
    raw = bytearray((TWO_JOINTS if data.draw(st.booleans()) else ODD).encode())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(raw)))
        junk = data.draw(st.binary(max_size=3) | st.sampled_from([b"{", b"}", b"\r", b" ", b"\n", b"-", b"e"]))
        cut = data.draw(st.integers(0, 3))
        raw[at:at + cut] = junk
    try:
        parse_bvh_text(bytes(raw), "fuzz.bvh")
    except BVHParseError:
        pass
