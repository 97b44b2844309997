"""Property tests (hypothesis): malformed task files, keypoints JSON, fixtures files, object.yaml and meshes.

Each test starts from a valid document and mutates it: values replaced by wrong types, huge and
non-finite numbers, names and structures; fields deleted and unknown ones added; keypoints
squeezed to a point or blown up to millimetre scale; then the bytes are written as YAML or JSON,
sometimes re-encoded or corrupted. The property: the command exits 2 with at most one line per
problem, each naming the file, and no traceback, and nothing is written; or it gives a valid
result (exit 0, strict JSON with finite numbers). `solve` runs in-process through `kpam_bt.cli.main`;
assets go through `load_asset`, which raises AssetError or returns an asset.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kpam_bt.cli import main
from kpam_bt.errors import AssetError
from kpam_bt.task import task_path
from kpam_bt.world.objects.asset import ObjectAsset, load_asset

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)

NAMES = ["all", "world", "rack/peg_base", "shelf/surface", "top_center", "handle_center", "mug", "shoe", "rack",
         "point_to_point", "half_space", "mug_on_rack", "upright", "visual.obj", "1e-3", "0.5", "yes", ""]
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.sampled_from([10**400, -10**400, 2**64]),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=10), st.sampled_from(NAMES),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(NAMES) | st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)

KEYPOINTS_W = {"top_center": [0.5, 0.0, 0.1], "bottom_center": [0.5, 0.0, 0.0], "handle_center": [0.56, 0.0, 0.05]}
FIXTURES = {
    "rack/peg_base": {"position": [0.5, 0.38, 0.22], "rpy_rad": [0.0, -0.35, -1.5708]},
    "shelf/surface": [[1, 0, 0, 0.45], [0, 1, 0, -0.38], [0, 0, 1, 0.1], [0, 0, 0, 1]],
}


@pytest.fixture(scope="module", autouse=True)
def _private_cache():
    with tempfile.TemporaryDirectory() as folder:
        before = os.environ.get("KPAM_BT_CACHE")
        os.environ["KPAM_BT_CACHE"] = folder
        yield
        if before is None:
            del os.environ["KPAM_BT_CACHE"]
        else:
            os.environ["KPAM_BT_CACHE"] = before


def leaves(value: Any) -> int:
    if isinstance(value, dict):
        return sum(leaves(v) for v in value.values()) + len(value)
    if isinstance(value, list):
        return sum(leaves(v) for v in value) + 1
    return 1


@st.composite
def mutated(draw, document: Any) -> Any:
    """`document` with one to three mutations at random places: a value replaced, a field deleted or added."""
    document = copy.deepcopy(document)
    for _ in range(draw(st.integers(1, 3))):
        node = document
        while isinstance(node, dict | list) and node:
            key = draw(st.sampled_from(sorted(node, key=str) if isinstance(node, dict) else range(len(node))))
            child = node[key]
            if isinstance(child, dict | list) and child and draw(st.booleans()):
                node = child
                continue
            action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
            if action == "replace":
                node[key] = draw(VALUES)
            elif action == "delete":
                del node[key]
            elif isinstance(node, dict):
                node[draw(st.sampled_from(NAMES) | st.text(max_size=6))] = draw(VALUES)
            else:
                node.append(draw(VALUES))
            break
    return document


def _damaged(draw, data: bytes, how: str, max_inserted: int) -> bytes:
    """`data` with up to `max_inserted` random bytes inserted ("insert"), cut short ("truncate"), or as it is."""
    if how == "insert":
        at = draw(st.integers(0, len(data)))
        return data[:at] + draw(st.binary(min_size=1, max_size=max_inserted)) + data[at:]
    if how == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    return data


@st.composite
def encoded(draw, document: Any, as_json: bool) -> bytes:
    """The document as JSON or YAML bytes, sometimes re-encoded or with bytes corrupted."""
    text = json.dumps(document) if as_json else yaml.safe_dump(document, allow_unicode=True)
    how = draw(st.sampled_from(["utf-8"] * 6 + ["utf-16", "latin-1", "insert", "truncate"]))
    if how in ("utf-16", "latin-1"):
        return (text + "é").encode(how, errors="replace")
    return _damaged(draw, text.encode(), how, max_inserted=4)


def files_in(folder: Path) -> dict[Path, bytes]:
    return {path: path.read_bytes() for path in folder.rglob("*") if path.is_file()}


def check_solve(folder: Path, argv: list[str], names: tuple[str, ...], max_problems: int) -> None:
    """The property for one `kpam-bt solve` run (see the module docstring)."""
    before = files_in(folder)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    assert files_in(folder) == before
    lines = [line for line in err.getvalue().splitlines() if not line.startswith("pybullet build time")]
    assert "Traceback" not in err.getvalue()
    if code == 2:
        assert 1 <= len(lines) <= max_problems and len(set(lines)) == len(lines), lines
        for line in lines:
            assert line.startswith("kpam-bt solve: error: "), line
            assert any(f"{name}: " in line or f"{name}, " in line for name in names), line
        return
    assert code == 0 and not lines, (code, lines)
    result = json.loads(out.getvalue().splitlines()[-1], parse_constant=lambda token: pytest.fail(f"{token} in JSON"))
    numbers = [result["cost"], result["max_violation"], *np.ravel(result["T_action"])]
    assert all(math.isfinite(number) for number in numbers)


def shipped(name: str) -> dict:
    return yaml.safe_load(task_path(name).read_text())


@FUZZ
@given(data=st.data())
def test_fuzzed_task_files(data):
    base = data.draw(st.sampled_from(["mug_on_rack", "mug_on_shelf", "bare"]))
    document = shipped("mug_on_shelf" if base == "bare" else base)
    if base == "bare":
        document = {"category": document["category"], **document["kpam"]}
    document = data.draw(mutated(document))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "task.yaml").write_bytes(data.draw(encoded(document, as_json=False)))
        (folder / "kp.json").write_text(json.dumps(KEYPOINTS_W))
        argv = ["solve", str(folder / "task.yaml"), "--keypoints", str(folder / "kp.json"), "--json"]
        check_solve(folder, argv, ("task.yaml",), leaves(document) + 2)


@st.composite
def keypoint_documents(draw) -> Any:
    """Valid keypoints squeezed, scaled (millimetres) or shifted, then perhaps mutated."""
    P = np.array(list(KEYPOINTS_W.values()))
    centre = P.mean(axis=0)
    scale = draw(st.sampled_from([1.0, 0.0, 1e-4, 0.2, 3.0, 1000.0]))
    shift = draw(st.sampled_from([0.0, 1.0, 20.0, 1e300]))
    document = {name: (centre + scale * (p - centre) + shift).tolist() for name, p in zip(KEYPOINTS_W, P)}
    return draw(mutated(document)) if draw(st.booleans()) else document


@FUZZ
@given(data=st.data())
def test_fuzzed_keypoints_json(data):
    document = data.draw(keypoint_documents())
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "kp.json").write_bytes(data.draw(encoded(document, as_json=True)))
        argv = ["solve", data.draw(st.sampled_from(["mug_on_rack", "mug_on_shelf"])), "--keypoints", str(folder / "kp.json"), "--json"]
        check_solve(folder, argv, ("kp.json",), leaves(document) + 2)


@FUZZ
@given(data=st.data())
def test_fuzzed_fixtures_files(data):
    as_json = data.draw(st.booleans())
    document = data.draw(mutated(FIXTURES))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        name = "fx.json" if as_json else "fx.yaml"
        (folder / name).write_bytes(data.draw(encoded(document, as_json=as_json)))
        (folder / "kp.json").write_text(json.dumps(KEYPOINTS_W))
        argv = ["solve", "mug_on_rack", "--keypoints", str(folder / "kp.json"), "--fixtures", str(folder / name), "--json"]
        check_solve(folder, argv, (name,), leaves(document) + 2)


@pytest.fixture(scope="module")
def box_asset(tmp_path_factory) -> Path:
    """A user's asset: a 6 x 6 x 9 cm box of 0.3 kg with one convex collision piece."""
    directory = tmp_path_factory.mktemp("box")
    box = trimesh.creation.box(extents=[0.06, 0.06, 0.09])
    box.export(directory / "visual.obj")
    box.export(directory / "collision.obj")
    spec = {"category": "mug", "name": "box", "visual": "visual.obj", "collision": ["collision.obj"], "mass_kg": 0.3,
            "keypoints": {"top_center": [0, 0, 0.045], "bottom_center": [0, 0, -0.045], "handle_center": [0.04, 0, 0]},
            "tags": ["regular"], "color": [0.8, 0.2, 0.2], "generator": {"kind": "box"}}
    (directory / "object.yaml").write_text(yaml.safe_dump(spec))
    load_asset(directory)  # valid as written
    return directory


def check_asset(directory: Path, max_problems: int) -> None:
    """The property for one `load_asset`: AssetError, one line per problem naming object.yaml, nothing written; or an asset."""
    before = files_in(directory)
    try:
        asset = load_asset(directory)
    except AssetError as error:
        assert 1 <= len(error.problems) <= max_problems and len(set(error.problems)) == len(error.problems)
        for problem in error.problems:
            assert "\n" not in problem and problem.startswith(f"{directory / 'object.yaml'}: "), problem
    else:
        assert isinstance(asset, ObjectAsset) and np.all(np.isfinite(asset.inertia_diag_kgm2)) and asset.mass_kg > 0
    assert files_in(directory) == before


@FUZZ
@given(data=st.data())
def test_fuzzed_object_yaml(data, box_asset):
    document = data.draw(mutated(yaml.safe_load((box_asset / "object.yaml").read_text())))
    with tempfile.TemporaryDirectory() as folder:
        directory = Path(folder) / "asset"
        shutil.copytree(box_asset, directory)
        (directory / "object.yaml").write_bytes(data.draw(encoded(document, as_json=data.draw(st.booleans()))))
        check_asset(directory, leaves(document) + 2)


@st.composite
def mesh_bytes(draw, original: bytes) -> bytes:
    """Broken or implausible versions of an OBJ mesh: degenerate, scaled, non-finite, corrupt, truncated."""
    how = draw(st.sampled_from(["triangle", "line", "scale", "nan", "faces", "binary", "insert", "truncate", "empty"]))
    if how == "triangle":
        return b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n"
    if how == "line":
        return b"v 0 0 0\nv 0.1 0 0\nv 0.2 0 0\nv 0.3 0 0\nf 1 2 3\nf 2 3 4\n"
    if how == "empty":
        return b""
    lines = original.decode().splitlines()
    if how in ("scale", "nan"):
        factor = draw(st.sampled_from([1e-4, 1000.0, 1e300]))
        lines = [
            "v " + " ".join("nan" if how == "nan" and i == 0 else repr(float(x) * factor) for i, x in enumerate(line.split()[1:4]))
            if line.startswith("v ") else line for line in lines
        ]
    if how == "faces":
        lines = [line.replace("f 1 ", "f 999 ") for line in lines]
    data = ("\n".join(lines) + "\n").encode()
    if how == "binary":
        return draw(st.binary(min_size=1, max_size=200))
    return _damaged(draw, data, how, max_inserted=8)


@FUZZ
@given(data=st.data())
def test_fuzzed_meshes(data, box_asset):
    name = data.draw(st.sampled_from(["visual.obj", "collision.obj"]))
    content = data.draw(mesh_bytes((box_asset / name).read_bytes()))
    with tempfile.TemporaryDirectory() as folder:
        directory = Path(folder) / "asset"
        shutil.copytree(box_asset, directory)
        (directory / name).write_bytes(content)
        check_asset(directory, 4)
