import contextlib
import math

import pytest
import torch

from ssao_torch import Camera
from ssao_torch.conventions import ndc_to_grid, ndc_to_pixel, pixel_centers_ndc, uv_to_texel


def test_look_at_maps_target_to_image_centre_and_negative_z():
    cam = Camera.look_at((1.0, 2.0, 3.0), (0.5, 1.0, -2.0), (0.0, 1.0, 0.0), 50.0, 32, 24, near=0.1, far=50.0,
                         dtype=torch.float64)
    tgt = torch.tensor([0.5, 1.0, -2.0, 1.0], dtype=torch.float64)
    pv = cam.view[0] @ tgt
    assert pv[2] < 0 and abs(pv[0]) < 1e-12 and abs(pv[1]) < 1e-12
    clip = cam.proj[0] @ pv
    assert torch.allclose(clip[:2] / clip[3], torch.zeros(2, dtype=torch.float64), atol=1e-12)
    # view is a rigid transform
    R = cam.view[0, :3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(cam.eye[0], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), atol=1e-12)


def test_projection_near_far_map_to_ndc_minus_one_plus_one():
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, 8, 8, near=0.5, far=20.0,
                         dtype=torch.float64)
    for z, want in ((-0.5, -1.0), (-20.0, 1.0)):
        c = cam.proj[0] @ torch.tensor([0.0, 0.0, z, 1.0], dtype=torch.float64)
        assert abs(c[2] / c[3] - want) < 1e-12
    near, far = cam.near_far
    assert abs(near.item() - 0.5) < 1e-12 and abs(far.item() - 20.0) < 1e-9
    # the top edge of the frustum maps to ndc y = +1 (row 0 = top)
    t = math.tan(math.radians(30.0))
    c = cam.proj[0] @ torch.tensor([0.0, t, -1.0, 1.0], dtype=torch.float64)
    assert abs(c[1] / c[3] - 1.0) < 1e-12


def test_batched_look_at_and_explicit_matrices():
    eye = torch.tensor([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0]])
    cam = Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0, 16, 12)
    assert cam.batch_size == 2 and cam.view.shape == (2, 4, 4) and cam.proj.shape == (2, 4, 4)
    single = Camera.look_at(eye[1], (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0, 16, 12)
    assert torch.allclose(cam[1].view, single.view) and torch.allclose(cam[1].proj, single.proj)
    explicit = Camera(view=cam.view, proj=cam.proj[0], width=16, height=12)
    assert explicit.proj.shape == (2, 4, 4)
    both = Camera.cat([cam[0], cam[1]])
    assert torch.equal(both.view, cam.view)


def test_pixel_centres_and_grid_conventions():
    H, W = 4, 6
    xy = pixel_centers_ndc(H, W, dtype=torch.float64)
    assert xy.shape == (H, W, 2)
    assert abs(xy[0, 0, 0] - (-1 + 1 / W)) < 1e-12 and abs(xy[0, 0, 1] - (1 - 1 / H)) < 1e-12  # top-left
    pix = ndc_to_pixel(xy, H, W)
    assert torch.allclose(pix[2, 3], torch.tensor([3.5, 2.5], dtype=torch.float64))
    # grid_sample at the pixel centres reproduces the image exactly (align_corners=False)
    img = torch.arange(H * W, dtype=torch.float64).reshape(1, 1, H, W)
    out = torch.nn.functional.grid_sample(img, ndc_to_grid(xy)[None], align_corners=False)
    assert torch.allclose(out, img, atol=1e-9)
    # GL_NEAREST texel of each pixel centre is that pixel
    uv = xy * 0.5 + 0.5
    row, col = uv_to_texel(uv, H, W)
    assert torch.equal(row, torch.arange(H)[:, None].expand(H, W))
    assert torch.equal(col, torch.arange(W)[None, :].expand(H, W))


@pytest.mark.parametrize("kwargs, exc, text", [
    (dict(eye=(0, 0, 0), target=(0, 0, 0)), ValueError, "target"),
    (dict(up=(0, 0, 1)), ValueError, "up"),
    (dict(fov_y=180.0), ValueError, "fov_y"),
    (dict(eye=(0.0, 1.0)), ValueError, "eye"),
    (dict(width=0), ValueError, "width"),
    (dict(width=8.0), TypeError, "width"),
    (dict(near=1.0, far=0.5), ValueError, "near"),
])
def test_look_at_bad_input(kwargs, exc, text):
    args = dict(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y=60.0, width=8, height=6)
    # up parallel to the view direction: eye -> target is along -z, up (0,0,1) is parallel
    args.update(kwargs)
    with pytest.raises(exc, match=text):
        Camera.look_at(**args)


def test_explicit_matrix_bad_input():
    with pytest.raises(ValueError, match="view"):
        Camera(view=torch.eye(3), proj=torch.eye(4), width=4, height=4)
    with pytest.raises(TypeError, match="proj"):
        Camera(view=torch.eye(4), proj=torch.eye(4, dtype=torch.int64), width=4, height=4)
    with pytest.raises(ValueError, match="batch"):
        Camera(view=torch.eye(4).expand(2, 4, 4), proj=torch.eye(4).expand(3, 4, 4), width=4, height=4)
    with pytest.raises(TypeError, match="view"):
        Camera(view=[[1.0]], proj=torch.eye(4), width=4, height=4)


def test_orthographic_projection_is_refused_where_perspective_is_assumed():
    from ssao_torch import Mesh, rasterize

    ortho = torch.eye(4)
    ortho[2, 2] = -0.1
    cam = Camera(view=torch.eye(4), proj=ortho, width=4, height=4)
    assert not cam.is_perspective
    mesh = Mesh(torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 1.0, -1.0]]), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ValueError, match="perspective"):
        rasterize(mesh, cam)
    with pytest.raises(ValueError, match="proj"):
        cam.near_far
    assert Camera.look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 4, 4).is_perspective


def test_convention_helpers_raise_typed_errors():
    from ssao_torch.conventions import look_at_view, perspective

    with pytest.raises(ValueError, match="fov_y_deg"):
        perspective(torch.tensor([0.0]), 1.0, 0.1, 10.0)
    with pytest.raises(ValueError, match="near"):
        perspective(torch.tensor([40.0]), 1.0, 1.0, 0.5)
    e = torch.zeros(1, 3)
    with pytest.raises(ValueError, match="target"):
        look_at_view(e, e, torch.tensor([[0.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match="up"):
        look_at_view(e, torch.tensor([[0.0, 1.0, 0.0]]), torch.tensor([[0.0, 2.0, 0.0]]))
    with pytest.raises(ValueError, match="xy_ndc"):
        ndc_to_grid(torch.zeros(3))


def test_hostile_camera_arguments_raise_typed_errors_naming_them():
    """Reliability #9 (fuzz): a singular view, NaN/str field of view, tensor near/far."""
    P = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4).proj
    with pytest.raises(ValueError, match=r"^view: expected invertible"):
        Camera(view=torch.zeros(4, 4), proj=P, width=4, height=4)
    far_away = torch.eye(4)
    far_away[:3, 3] = torch.tensor([700.0, -300.0, 1200.0])  # a translation far from the origin is fine
    assert Camera(view=far_away, proj=P, width=4, height=4).eye.abs().max() > 1000
    args = ((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match=r"^fov_y: expected degrees"):
        Camera.look_at(*args, float("nan"), 4, 4)
    with pytest.raises(TypeError, match=r"^fov_y: "):
        Camera.look_at(*args, "60", 4, 4)
    with pytest.raises(TypeError, match=r"^far: expected a float"):
        Camera.look_at(*args, 60.0, 4, 4, far=torch.tensor([10.0, 20.0]))
    with pytest.raises(ValueError, match=r"^near/far"):
        Camera.look_at(*args, 60.0, 4, 4, far=float("inf"))
    infinite_far = P.clone()
    infinite_far[0, 2, 2] = -1.0  # lim far → inf of gluPerspective
    near, far = Camera(view=torch.eye(4), proj=infinite_far, width=4, height=4).near_far
    assert float(far) == math.inf and abs(float(near) - 0.05) < 1e-4  # documented: far = inf


def test_image_size_and_type_checks_are_one_rule():
    """width/height: the same check in the constructor and in look_at; check_camera names its argument."""
    from ssao_torch.camera import check_camera

    P = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4).proj
    for make in (lambda w, h: Camera(view=torch.eye(4), proj=P, width=w, height=h),
                 lambda w, h: Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, w, h)):
        with pytest.raises(TypeError, match=r"^width: expected an int, got float"):
            make(4.0, 4)
        with pytest.raises(TypeError, match=r"^height: expected an int, got bool"):
            make(4, True)
        with pytest.raises(ValueError, match=r"^height: expected >= 1, got 0"):
            make(4, 0)
    cam = Camera(view=torch.eye(4), proj=P, width=4, height=4)
    assert check_camera(cam) is cam
    with pytest.raises(TypeError, match=r"^prev: expected a ssao_torch.Camera, got Tensor"):
        check_camera(torch.eye(4), "prev")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_cameras_compute_eye_and_near_far_in_float32(dtype):
    """Fuzz (issue #9): a half camera was accepted but ``.eye`` raised (linalg.inv has no Half).
    Documented choice: half cameras are accepted; eye/near_far are computed and returned in float32."""
    from ssao_torch.conventions import perspective

    P = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)[0]
    cam = Camera(view=torch.eye(4).to(dtype), proj=P.to(dtype), width=4, height=4)
    assert cam.dtype == dtype and cam.eye.dtype == torch.float32 and torch.equal(cam.eye, torch.zeros(1, 3))
    near, far = cam.near_far
    assert near.dtype == far.dtype == torch.float32 and abs(float(near) - 0.1) < 1e-3
    assert math.isfinite(float(far)) and float(far) > float(near)
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4, dtype=dtype)
    assert cam.view.dtype == cam.proj.dtype == dtype
    assert torch.allclose(cam.eye, torch.tensor([[0.0, 0.0, 3.0]]), atol=1e-2)
    assert abs(float(cam.near_far[0]) - 0.05) < 1e-3
    # a projection float16 cannot represent names near/far (proj[2, 3] underflows to 0)
    with pytest.raises(ValueError, match=r"^near/far: .*not representable") if dtype == torch.float16 \
            else contextlib.nullcontext():  # bfloat16 has float32's exponent range
        Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4, 1e-30, 100.0, dtype=dtype)
    for bad in (torch.int64, torch.bool, "float32"):
        with pytest.raises(TypeError, match=r"^dtype: "):
            Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4, dtype=bad)


def test_near_far_is_float64_finite_or_plus_inf_for_an_infinite_far_projection():
    """Fuzz (issue #9): near_far returned inf (far 1e30 in float32) and -inf (proj[2, 2] = 1).
    Documented: far = +inf exactly when proj[2, 2] = -1 (the infinite-far projection); a proj
    whose near/far are not 0 < near < far is refused (ValueError naming proj); never -inf or NaN."""
    from ssao_torch.conventions import perspective

    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4, 0.5, 1e30)
    assert float(cam.proj[0, 2, 2]) == -1.0  # (far + near) / (near - far) rounds to -1 in float32
    near, far = cam.near_far
    assert abs(float(near) - 0.5) < 1e-6 and float(far) == math.inf
    # float64 keeps that far plane finite
    near, far = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 4, 4, 0.5, 1e10,
                               dtype=torch.float64).near_far
    assert abs(float(far) / 1e10 - 1.0) < 1e-5
    # a float32 matrix with a large far ratio: computed in float64, no overflow/rounding to inf
    P = perspective(torch.tensor([60.0], dtype=torch.float64), 1.0, 1e-2, 1e4).float()
    near, far = Camera(view=torch.eye(4), proj=P, width=4, height=4).near_far
    assert near.dtype == torch.float32 and abs(float(far) / 1e4 - 1.0) < 0.1
    for a in (1.0, 0.5, -0.5, 3.0):  # near at infinity / far behind the camera / near > far
        Q = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)[0]
        Q[2, 2] = a
        with pytest.raises(ValueError, match=r"^proj: expected a perspective with 0 < near < far"):
            Camera(view=torch.eye(4), proj=Q, width=4, height=4).near_far
    Q = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)[0]
    Q[2, 3] = 0.2  # near < 0
    with pytest.raises(ValueError, match=r"^proj: "):
        Camera(view=torch.eye(4), proj=Q, width=4, height=4).near_far


@pytest.mark.parametrize("name, value, exc", [
    ("up", None, TypeError), ("target", "abc", TypeError), ("eye", b"xyz", TypeError),
    ("eye", [[0.0, 0.0], [1.0]], TypeError), ("up", object(), TypeError),
    ("target", torch.tensor([1.0, 2.0, 3.0]) * 1j, TypeError), ("eye", (0.0, math.nan, 3.0), ValueError),
])
def test_look_at_errors_name_the_argument(name, value, exc):
    """Fuzz (issue #9): up=None gave 'must be real number, not NoneType', target='abc' gave
    "new(): invalid data type 'str'"; both name the argument now."""
    args = dict(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y=60.0, width=4, height=4)
    args[name] = value
    with pytest.raises(exc, match=rf"^{name}: "):
        Camera.look_at(**args)
