"""The scene simulator: exact geometry, effect composition, compositing, determinism, round trip."""

import copy
import hashlib
import math

import numpy as np
import pytest
import torch
import yaml

from moenerf.cameras import rays_from_pose
from moenerf.data.blender import load_blender
from moenerf.data.simulate import SpecError, builtin_scenes, load_spec, shading, simulate
from moenerf.data.simulate.cameras import focal_length, look_at, split_poses
from moenerf.data.simulate.geometry import Box, Capsule, Cylinder, Disc, Sphere, Torus
from moenerf.data.simulate.render import camera_rays, compile_scene, render_view, trace

# ----------------------------------------------------------------------------- geometry


def _sdf(shape, p):
    """Reference signed distances, written independently of the intersection code."""
    if isinstance(shape, Sphere):
        return np.linalg.norm(p, axis=-1) - shape.radius
    if isinstance(shape, Box):
        q = np.abs(p) - shape.inner
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0) - shape.rounding
    if isinstance(shape, Torus):
        ring = np.hypot(p[:, 0], p[:, 1]) - shape.major
        return np.hypot(ring, p[:, 2]) - shape.minor
    if isinstance(shape, Cylinder):
        q = np.stack([np.hypot(p[:, 0], p[:, 1]) - shape.radius, np.abs(p[:, 2]) - shape.half_height], axis=-1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
    if isinstance(shape, Capsule):
        axis = np.zeros_like(p)
        axis[:, 2] = np.clip(p[:, 2], -shape.half_height, shape.half_height)
        return np.linalg.norm(p - axis, axis=-1) - shape.radius
    raise TypeError(shape)


SOLIDS = [
    Sphere(0.7),
    Box([0.8, 0.5, 1.1]),
    Box([0.8, 0.6, 1.0], rounding=0.15),
    Torus(0.6, 0.2),
    Cylinder(0.4, 1.2),
    Capsule(0.3, 0.8),
]


def _random_rays(count, seed, lo=-0.9, hi=0.9):
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(count, 3))
    origins *= 3.0 / np.linalg.norm(origins, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, size=(count, 3))
    dirs = targets - origins
    # directions of any length: the world parameter t must not depend on it
    return origins, dirs * rng.uniform(0.3, 2.0, size=(count, 1))


@pytest.mark.parametrize("shape", SOLIDS, ids=lambda s: type(s).__name__ + ("_rounded" if getattr(s, "rounding", 0) else ""))
def test_crossings_are_exact_and_complete(shape):
    lo, hi = shape.bounds()
    origins, dirs = _random_rays(150, seed=1, lo=1.2 * lo, hi=1.2 * hi)
    t = shape.crossings(origins, dirs)
    found = np.isfinite(t)
    assert found.any(axis=1).mean() > 0.4  # enough rays hit to make the test meaningful
    points = origins[:, None] + t[:, :, None] * dirs[:, None]
    assert np.abs(_sdf(shape, points[found])).max() < 1e-7
    assert np.all(np.diff(np.where(found, t, 1e9), axis=1) >= 0)  # sorted
    # brute force: sample each ray densely; sign changes of the SDF = crossings found
    samples = np.linspace(0.0, 3.0, 3001)
    along = origins[:, None] + samples[None, :, None] * dirs[:, None]
    length = np.linalg.norm(dirs, axis=1)
    sdf = _sdf(shape, along.reshape(-1, 3)).reshape(len(origins), -1)
    changes = (np.diff(np.sign(sdf), axis=1) != 0).sum(axis=1)
    reach = found.sum(axis=1) == (np.isfinite(t) & (t < 3.0)).sum(axis=1)
    # rays grazing the surface (|sdf| tiny near its minimum) may change sign between samples
    clear = np.abs(sdf).min(axis=1) > 1e-3 * length
    tangent_free = clear | (changes > 0)
    assert np.array_equal(changes[tangent_free & reach], found.sum(axis=1)[tangent_free & reach])
    # normals point outward: stepping along the normal increases the SDF
    normals = shape.normal(points[found])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert np.all(_sdf(shape, points[found] + 1e-4 * normals) > 0)


def test_torus_has_four_crossings_through_its_hole():
    torus = Torus(0.6, 0.2)
    t = torus.crossings(np.array([[-3.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert np.allclose(t, [[2.2, 2.6, 3.4, 3.8]], atol=1e-12)


def test_disc_is_hit_once_inside_its_radius():
    disc = Disc(1.0)
    t = disc.crossings(np.array([[0.5, 0.0, 2.0], [1.5, 0.0, 2.0], [0.0, 0.0, 2.0]]),
                       np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]))
    assert t[0, 0] == pytest.approx(2.0) and np.isinf(t[1, 0]) and np.isinf(t[2, 0])


def test_camera_rays_match_the_package_convention():
    c2w = look_at(np.array([[1.0, -3.0, 2.0]]), [0.0, 0.0, 0.0])[0]
    o, d = camera_rays(c2w, 7, 5, 6.5)
    o_ref, d_ref = rays_from_pose(torch.tensor(c2w), 5, 7, 6.5)
    assert np.allclose(o, o_ref.numpy()) and np.allclose(d, d_ref.numpy(), atol=1e-12)


def test_camera_rigs_are_deterministic_distinct_and_look_at_the_target():
    rig = load_spec("diffuse").cameras
    train, test = split_poses(rig, "train"), split_poses(rig, "test")
    assert train.shape == (100, 4, 4) and test.shape == (50, 4, 4)
    assert np.array_equal(train, split_poses(rig, "train"))  # determinism: the same computation twice
    gaps = np.linalg.norm(test[:, None, :3, 3] - train[None, :, :3, 3], axis=-1).min(axis=1)
    assert gaps.min() > 1e-3  # no test camera sits on a training camera
    for poses in (train, test):
        rot = poses[:, :3, :3]
        assert np.allclose(rot.transpose(0, 2, 1) @ rot, np.eye(3), atol=1e-12)
        assert np.allclose(np.linalg.det(rot), 1.0)
        to_target = -poses[:, :3, 3] / np.linalg.norm(poses[:, :3, 3], axis=1, keepdims=True)
        assert np.allclose(-poses[:, :3, 2], to_target)
        elevation = np.degrees(np.arcsin(poses[:, 2, 3] / rig.radius))
        assert elevation.min() >= rig.elevation[0] and elevation.max() <= rig.elevation[1]


# ----------------------------------------------------------------------------- specs


def _tiny_spec(**material_effects):
    """A sphere and a box on a disc, with the given effects on the sphere's material."""
    effects = material_effects or {"albedo": {"color": [0.8, 0.3, 0.2]}}
    return {
        "name": "tiny",
        "kind": "simulated",
        "simulator": {
            "supersample": 1,
            "cameras": {"train": 2, "val": 1, "test": 2, "resolution": 16, "radius": 4.0},
            "lights": {"ambient": 0.3, "directional": [{"direction": [1.0, -1.0, 2.0], "intensity": 0.7}]},
            "materials": {
                "ball": effects,
                "tex": {"albedo": {"color": [0.9, 0.9, 0.8], "texture": {
                    "kind": "checker", "frequency": 3.0, "color": [0.2, 0.3, 0.6]}}},
            },
            "objects": [
                {"shape": "sphere", "radius": 0.6, "material": "ball", "position": [0.0, 0.0, 0.1]},
                {"shape": "box", "size": [0.5, 0.5, 0.5], "rounding": 0.05, "material": "tex",
                 "position": [0.6, 0.4, -0.2], "rotation": [0.0, 0.0, 30.0]},
                {"shape": "disc", "radius": 1.0, "material": "tex", "position": [0.0, 0.0, -0.5]},
            ],
        },
    }


def _with(doc, path, value):
    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("simulator", "materials", "ball", "specular"), {"shine": 3}, r"simulator\.materials\.ball\.specular\.shine: unknown key"),
        (("simulator", "objects", 0, "shape"), "cube", r"simulator\.objects\[0\]\.shape: unknown or missing shape 'cube'"),
        (("simulator", "objects", 0, "material"), "steel", r"simulator\.objects\[0\]\.material: unknown material 'steel'"),
        (("simulator", "objects", 0, "radius"), -1.0, r"simulator\.objects\[0\]\.radius: must be > 0"),
        (("simulator", "objects", 1, "height"), 1.0, r"simulator\.objects\[1\]\.height: unknown key"),
        (("simulator", "materials", "tex", "albedo", "texture", "kind"), "plaid", r"texture\.kind: unknown texture 'plaid'"),
        (("simulator", "materials", "ball", "transparency"), {"opacity": 1.5}, r"transparency\.opacity: must be <= 1"),
        (("simulator", "cameras", "resolution"), [16, 0], r"simulator\.cameras\.resolution\[1\]: must be >= 1"),
        (("simulator", "cameras", "lens"), 50, r"simulator\.cameras\.lens: unknown key"),
        (("simulator", "supersample"), "lots", r"simulator\.supersample: expected a finite number"),
        (("simulator", "lights", "directional", 0, "direction"), [0, 0, 0], r"directional\[0\]\.direction: must be a non-zero"),
        (("kind",), "blender", r"kind: expected 'simulated'"),
        (("simulator", "shadows"), True, r"simulator\.shadows: unknown key"),
    ],
)
def test_spec_errors_name_the_key(path, value, message):
    with pytest.raises(SpecError, match=message):
        load_spec(_with(_tiny_spec(), path, value))


def test_spec_error_from_a_file_names_the_file(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(_with(_tiny_spec(), ("simulator", "objects", 2, "radius"), "big")))
    with pytest.raises(SpecError, match=r"mine\.yaml: simulator\.objects\[2\]\.radius: expected a finite number"):
        load_spec(path)
    with pytest.raises(SpecError, match="unknown scene 'no_such_scene'"):
        load_spec("no_such_scene")


def test_builtin_scenes_ship_and_declare_their_effects():
    scenes = builtin_scenes()
    assert {"diffuse", "glossy", "translucent"} <= set(scenes)
    effects = {}
    for name in ("diffuse", "glossy", "translucent"):
        doc = yaml.safe_load(scenes[name].read_text())
        assert doc["name"] == name and doc["kind"] == "simulated" and "simulator" in doc
        spec = load_spec(name)
        assert spec.cameras.count("train") == 100 and spec.cameras.count("val") == 20
        assert spec.cameras.count("test") == 50 and (spec.cameras.width, spec.cameras.height) == (100, 100)
        effects[name] = {e for m in spec.materials.values() for e in m.effects}
        kinds = {m.albedo.texture.kind for m in spec.materials.values() if m.albedo and m.albedo.texture}
        assert kinds, f"{name} has no textured material"
        lo, hi = compile_scene(spec).aabb
        assert np.all(lo >= -1.2) and np.all(hi <= 1.2)  # object-centric, about [-1, 1]^3
    assert effects["diffuse"] == {"albedo"}
    assert "specular" in effects["glossy"] and "transparency" not in effects["glossy"]
    assert "transparency" in effects["translucent"]


def test_scene_dir_from_environment(tmp_path, monkeypatch):
    (tmp_path / "mine.yaml").write_text(yaml.safe_dump(_with(_tiny_spec(), ("name",), "mine")))
    monkeypatch.setenv("MOENERF_SCENE_DIR", str(tmp_path))
    assert "mine" in builtin_scenes() and load_spec("mine").name == "mine"


# ----------------------------------------------------------------------------- shading


def _spy(monkeypatch, effect):
    calls = []
    original = shading.EFFECTS[effect]

    def counted(ctx, params):
        calls.append(len(ctx.points))
        return original(ctx, params)

    monkeypatch.setitem(shading.EFFECTS, effect, counted)
    return calls


def _render_one(spec_doc, view=0, size=16, supersample=1):
    spec = load_spec(spec_doc)
    scene = compile_scene(spec)
    pose = split_poses(spec.cameras, "train")[view]
    return render_view(scene, pose, size, size, focal_length(spec.cameras, size), supersample)


def test_undeclared_effects_are_never_evaluated(monkeypatch):
    specular = _spy(monkeypatch, "specular")
    transparency = _spy(monkeypatch, "transparency")
    albedo = _spy(monkeypatch, "albedo")
    _render_one(_tiny_spec())
    assert specular == [] and transparency == []
    assert sum(albedo) > 0
    _render_one(_tiny_spec(albedo={"color": [0.8, 0.3, 0.2]}, specular={"strength": 0.5}))
    assert sum(specular) > 0 and transparency == []


def test_builtin_diffuse_scene_evaluates_no_specular(monkeypatch):
    specular = _spy(monkeypatch, "specular")
    image = _render_one("diffuse", size=12)
    assert specular == [] and image[..., 3].max() == 1.0


def _same_points_from_two_cameras(spec_doc):
    """Colours of the surface points camera A sees, shaded from camera A and from camera B."""
    scene = compile_scene(load_spec(spec_doc))
    cam_a, cam_b = look_at(np.array([[3.0, -2.0, 1.5], [-2.5, -2.5, 2.5]]), [0.0, 0.0, 0.0])
    o_a, d_a = camera_rays(cam_a, 24, 24, 30.0)
    first = trace(scene, o_a, d_a)
    hit = np.isfinite(first.first_t)
    points = o_a[hit] + first.first_t[hit, None] * d_a[hit]
    o_b = np.broadcast_to(cam_b[:3, 3], points.shape).copy()
    d_b = points - o_b
    d_b /= np.linalg.norm(d_b, axis=1, keepdims=True)
    second = trace(scene, o_b, d_b)
    seen = np.linalg.norm(o_b + second.first_t[:, None] * d_b - points, axis=1) < 1e-7
    assert seen.sum() > 30  # plenty of points visible from both cameras
    return first.premultiplied[hit][seen], second.premultiplied[seen]


def test_without_specular_colour_is_view_independent():
    from_a, from_b = _same_points_from_two_cameras(_tiny_spec())
    assert np.abs(from_a - from_b).max() < 1e-9


def test_specular_makes_colour_view_dependent():
    glossy = _tiny_spec(albedo={"color": [0.3, 0.3, 0.3]}, specular={"strength": 0.8, "shininess": 8.0})
    from_a, from_b = _same_points_from_two_cameras(glossy)
    assert np.abs(from_a - from_b).max() > 0.05


def test_textures_are_band_limited_and_follow_their_frequency():
    from moenerf.data.simulate.spec import Texture

    x = np.linspace(0.0, 2.0, 4001)
    coords = np.stack([x, np.full_like(x, 0.02), np.full_like(x, 0.02)], axis=-1)
    stripes = shading.texture_weight(Texture("stripes", 3.0, (0, 0, 0), axis=(1.0, 0.0, 0.0)), coords)
    rises = np.sum(np.diff((stripes > 0.5).astype(int)) == 1)
    assert rises == 6  # 3 cycles per unit over 2 units
    assert np.abs(np.diff(stripes)).max() < 0.05  # soft edges, no jumps at this sampling
    for kind in ("checker", "dots", "noise"):
        w = shading.texture_weight(Texture(kind, 4.0, (0, 0, 0)), coords)
        assert w.min() >= 0.0 and w.max() <= 1.0 and w.std() > 0.05


# ----------------------------------------------------------------------------- transparency


def _glass_doc(opacity, thin_shell=True, with_core=False):
    objects = [{"shape": "sphere", "radius": 0.8, "material": "glass"}]
    if with_core:
        objects.append({"shape": "sphere", "radius": 0.3, "material": "core"})
    return {"simulator": {
        "supersample": 1,
        "cameras": {"resolution": 16},
        "lights": {"ambient": 1.0, "directional": []},
        "materials": {"glass": {"albedo": {"color": [0.2, 0.4, 0.9]},
                                "transparency": {"opacity": opacity, "thin_shell": thin_shell}},
                      "core": {"albedo": {"color": [0.9, 0.5, 0.1]}}},
        "objects": objects,
    }}


def test_semi_transparent_layers_composite_front_to_back():
    o = 0.3
    scene = compile_scene(load_spec(_glass_doc(o, thin_shell=False, with_core=True)))
    centre = trace(scene, np.array([[0.0, -4.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    glass, core = np.array([0.2, 0.4, 0.9]), np.array([0.9, 0.5, 0.1])
    assert np.allclose(centre.premultiplied[0], o * glass + (1 - o) * core) and centre.alpha[0] == 1.0
    # a ray missing the core crosses the front and back faces of the shell
    side = trace(scene, np.array([[0.5, -4.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert side.alpha[0] == pytest.approx(1 - (1 - o) ** 2)
    assert np.allclose(side.premultiplied[0], (o + (1 - o) * o) * glass)


def test_semi_transparent_sheet_looks_the_same_from_both_sides():
    from moenerf.data.simulate.spec import DirectionalLight, Lights

    glass = load_spec(_glass_doc(0.3)).materials["glass"]
    lights = Lights((0.2, 0.2, 0.2), (DirectionalLight((0.0, 0.6, 0.8), (1.0, 1.0, 1.0), 0.7),))
    point, outward = np.array([[0.0, -0.8, 0.0]]), np.array([[0.0, -1.0, 0.0]])
    # from outside the facing normal is the outward one; from inside, through the shell, it is flipped
    outside = shading.shade(glass, shading.ShadeContext(point, outward, outward, point, lights))
    inside = shading.shade(glass, shading.ShadeContext(point, -outward, -outward, point, lights))
    assert np.allclose(outside.radiance, inside.radiance) and np.allclose(outside.opacity, inside.opacity)
    assert outside.radiance.max() > 0.2 * 0.9 + 0.1  # lit through the sheet, not only ambient


def test_thin_shell_opacity_grows_with_obliquity():
    o = 0.3
    scene = compile_scene(load_spec(_glass_doc(o)))
    rays = trace(scene, np.array([[0.0, -4.0, 0.0], [0.6, -4.0, 0.0]]), np.array([[0.0, 1.0, 0.0]] * 2))
    assert rays.alpha[0] == pytest.approx(1 - (1 - o) ** 2)  # normal incidence, two faces
    cos = math.sqrt(1 - (0.6 / 0.8) ** 2)
    assert rays.alpha[1] == pytest.approx(1 - (1 - o) ** (2 / cos))


def test_translucent_scene_has_partial_alpha_where_the_shell_is(monkeypatch):
    transparency = _spy(monkeypatch, "transparency")
    image = _render_one("translucent", size=20, supersample=1)
    alpha = image[..., 3]
    assert sum(transparency) > 0
    partial = (alpha > 0.2) & (alpha < 0.9)
    assert partial.sum() > 10  # whole regions, not only anti-aliased edges
    assert alpha.min() == 0.0 and alpha.max() == 1.0  # background and the opaque core


# ----------------------------------------------------------------------------- anti-aliasing


def test_supersampling_reduces_edge_aliasing():
    doc = _glass_doc(1.0)
    reference = _render_one(doc, size=16, supersample=12)[..., 3]
    errors = {s: np.abs(_render_one(doc, size=16, supersample=s)[..., 3] - reference).mean() for s in (1, 3)}
    assert errors[3] < 0.5 * errors[1]
    alpha = _render_one(doc, size=16, supersample=3)[..., 3]
    assert ((alpha > 0.0) & (alpha < 1.0)).any()  # edge pixels get fractional coverage


# ----------------------------------------------------------------------------- simulate


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_simulate_is_deterministic(tmp_path):
    a = simulate(_tiny_spec(), tmp_path / "a")
    b = simulate(_tiny_spec(), tmp_path / "b")
    assert _digest(a) == _digest(b) and len(_digest(a)) == 3 + 2 + 1 + 2


@pytest.mark.parametrize("format", ["blender", "llff"])
def test_the_views_rendered_in_threads_are_the_same_bytes(tmp_path, format):
    # each view is rendered on its own (one BLAS thread each): the count of view threads changes
    # when a view is rendered, not what it holds, nor the order the views are written in
    one = simulate(_tiny_spec(), tmp_path / "one", format=format, workers=1)
    three = simulate(_tiny_spec(), tmp_path / "three", format=format, workers=3)
    assert _digest(one) == _digest(three) and len(_digest(one)) >= 3
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        simulate(_tiny_spec(), tmp_path / "none", workers=0)


def test_simulate_then_load_round_trip(tmp_path):
    spec = load_spec(_tiny_spec())
    root = simulate(spec, tmp_path / "scene", num_train=3, num_val=0, num_test=2, resolution=(12, 10), supersample=2)
    scene = load_blender(root, background="white")
    assert [scene.split(s).num_images for s in ("train", "val", "test")] == [3, 0, 2]
    assert scene.split("train").images.shape == (3, 10, 12, 3)
    assert scene.split("test").focal == pytest.approx(focal_length(spec.cameras, 12))
    assert scene.meta["aabb_source"] == "metadata"
    assert torch.allclose(scene.aabb.double(), torch.tensor(compile_scene(spec).aabb), atol=1e-6)
    assert 0.0 < scene.near < 4.0 - 1.0 and scene.far > 4.0 + 1.0
    rig = spec.cameras
    assert np.allclose(scene.split("test").c2w.numpy(), split_poses(rig, "test")[:2], atol=1e-6)
    # the loaded pixels are the rendered ones, composited on white, up to 8-bit quantisation
    rendered = render_view(compile_scene(spec), split_poses(rig, "test")[1], 12, 10, focal_length(rig, 12), 2)
    expected = rendered[..., :3] * rendered[..., 3:] + (1 - rendered[..., 3:])
    assert np.abs(scene.split("test").images[1].numpy() - expected).max() <= 1.5 / 255
    assert scene.meta["json"]["train"]["simulator"]["name"] == "tiny"


def test_builtin_scenes_simulate_at_small_size(tmp_path):
    for name in ("diffuse", "glossy", "translucent"):
        root = simulate(name, tmp_path / name, num_train=1, num_val=0, num_test=1, resolution=16, supersample=1)
        scene = load_blender(root)
        assert scene.split("train").images.shape == (1, 16, 16, 3)
        covered = scene.split("train").alphas
        assert 0.05 < float(covered.mean()) < 0.9  # an object in the middle, background around
