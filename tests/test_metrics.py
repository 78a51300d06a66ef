"""Masked metrics and losses: against per-pixel loops, masking, NaN handling, bad input."""
import math

import pytest
import torch

from ssao_torch.fit import metrics
from ssao_torch.fit.metrics import evaluate, image_loss, mae, masked_mean, mse, per_view_mae, rmse, ssim_loss


def _data(seed=0, B=2, H=9, W=11, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    t = torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    m = torch.rand(B, 1, H, W, generator=g) > 0.3
    return p, t, m


def _loop(p, t, m, f):
    acc, n = 0.0, 0
    for b in range(p.shape[0]):
        for i in range(p.shape[2]):
            for j in range(p.shape[3]):
                if m[b, 0, i, j]:
                    acc += f(float(p[b, 0, i, j]) - float(t[b, 0, i, j]))
                    n += 1
    return acc / n


def test_against_loops():
    p, t, m = _data()
    assert float(mae(p, t, m)) == pytest.approx(_loop(p, t, m, abs), rel=1e-12)
    assert float(mse(p, t, m)) == pytest.approx(_loop(p, t, m, lambda e: e * e), rel=1e-12)
    assert float(rmse(p, t, m)) == pytest.approx(math.sqrt(_loop(p, t, m, lambda e: e * e)), rel=1e-12)
    ev = evaluate(p, t, m)
    assert ev["mae"] == pytest.approx(_loop(p, t, m, abs), rel=1e-12)
    assert ev["mean_error"] == pytest.approx(_loop(p, t, m, lambda e: e), rel=1e-12)
    assert ev["pixels"] == int(m.sum())
    pv = per_view_mae(p, t, m)
    for b in range(2):
        assert pv[b] == pytest.approx(_loop(p[b:b + 1], t[b:b + 1], m[b:b + 1], abs), rel=1e-12)


def test_background_is_ignored_even_if_nan():
    p, t, m = _data()
    p2, t2 = p.clone(), t.clone()
    p2[~m] = float("nan")
    t2[~m] = 123.0
    for f in (mae, mse, rmse, ssim_loss):
        assert float(f(p2, t2, m)) == pytest.approx(float(f(p, t, m)), rel=1e-10)
    # and the gradient of the loss does not see the NaNs either
    q = p2.clone().requires_grad_()
    mse(q, t2, m).backward()
    assert torch.isfinite(q.grad).all() and (q.grad[~m] == 0).all()


def test_nan_on_covered_pixel_raises():
    p, t, m = _data()
    idx = m.nonzero()[0].tolist()
    p[tuple(idx)] = float("nan")
    with pytest.raises(ValueError, match="pred: expected finite values on covered pixels"):
        mae(p, t, m)
    p, t, m = _data()
    t[tuple(idx)] = float("inf")
    with pytest.raises(ValueError, match="target"):
        mse(p, t, m)


def test_ssim_properties():
    p, t, m = _data(H=16, W=16)
    assert float(ssim_loss(p, p, m)) == pytest.approx(0.0, abs=1e-7)
    l1 = float(ssim_loss(p, t, m))
    assert 0.0 < l1 <= 1.0
    # closer images have a lower loss
    closer = p + 0.1 * (t - p)
    assert float(ssim_loss(closer, p, m)) < l1
    # differentiable
    q = t.clone().requires_grad_()
    ssim_loss(q, p, m).backward()
    assert torch.isfinite(q.grad).all()


def test_image_loss_dispatch():
    p, t, m = _data(H=12, W=12)
    assert float(image_loss("l2", p, t, m)) == float(mse(p, t, m))
    assert float(image_loss("l1", p, t, m)) == float(mae(p, t, m))
    assert float(image_loss("ssim", p, t, m)) == float(ssim_loss(p, t, m))
    with pytest.raises(ValueError, match="loss: expected one of"):
        image_loss("huber", p, t, m)


def test_pooled_over_views():
    # pooled mean: a view with more covered pixels weighs more
    p = torch.zeros(2, 1, 2, 2)
    t = torch.zeros(2, 1, 2, 2)
    t[0] = 1.0
    m = torch.zeros(2, 1, 2, 2, dtype=torch.bool)
    m[0, 0, 0, 0] = True
    m[1] = True
    assert float(mae(p, t, m)) == pytest.approx(1 / 5)


def test_bad_input():
    p, t, m = _data()
    with pytest.raises(ValueError, match="target: expected shape"):
        mae(p, t[:, :, :-1], m)
    with pytest.raises(ValueError, match="pred: expected shape"):
        mae(p[:, 0], t, m)
    with pytest.raises(TypeError, match="mask: expected a bool tensor"):
        mae(p, t, m.float())
    with pytest.raises(TypeError, match="pred: expected a torch.Tensor"):
        mae(p.numpy(), t, m)
    with pytest.raises(TypeError, match="pred: expected a floating-point tensor"):
        mae(p.long(), t, m)
    with pytest.raises(ValueError, match="mask: expected at least one covered pixel"):
        mae(p, t, torch.zeros_like(m))
    with pytest.raises(ValueError, match="window_size"):
        ssim_loss(p, t, m, window_size=4)
    with pytest.raises(ValueError, match="mask"):
        masked_mean(p, m[:, :, :-1])


def test_rmse_gradient_is_finite_at_zero_error():
    """Reliability #9 (fuzz): sqrt has no derivative at 0; rmse's gradient there is 0, not NaN."""
    from ssao_torch.fit.metrics import rmse

    t = torch.rand(1, 1, 4, 5)
    p = t.clone().requires_grad_()
    m = torch.ones(1, 1, 4, 5, dtype=torch.bool)
    r = rmse(p, t, m)
    r.backward()
    assert float(r.detach()) == 0.0 and bool(torch.isfinite(p.grad).all()) and float(p.grad.abs().max()) == 0.0
    p2 = (t + 0.1).requires_grad_()
    rmse(p2, t, m).backward()
    torch.testing.assert_close(p2.grad, torch.full_like(t, 1 / 20))  # d sqrt(mean(e²)) / dp = e / (N · rmse)


# ---------------------------------------------------------------- overflow (fuzz findings)
def test_masked_mean_refuses_inf_on_covered_pixels_only():
    x = torch.ones(1, 1, 4, 4)
    mask = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    x[0, 0, 0, 0] = math.inf
    with pytest.raises(ValueError, match=r"^x: .*1 non-finite"):
        metrics.masked_mean(x, mask)
    mask[0, 0, 0, 0] = False
    assert float(metrics.masked_mean(x, mask)) == 1.0


def test_half_mean_over_many_pixels_does_not_overflow():
    # 2^17 ones: a float16 sum is inf (max 65504); the accumulation is float64
    x = torch.ones(1, 1, 256, 512, dtype=torch.float16)
    mask = torch.ones(1, 1, 256, 512, dtype=torch.bool)
    out = metrics.masked_mean(x, mask)
    assert out.dtype == torch.float16 and float(out) == 1.0
    assert float(metrics.mae(x * 0.5, x, mask)) == 0.5


@pytest.mark.parametrize("fn", ["mse", "rmse", "mae", "ssim_loss"])
def test_overflowing_metric_raises_naming_the_inputs(fn):
    pred = torch.full((1, 1, 8, 8), 1e30)
    target = torch.zeros(1, 1, 8, 8)
    mask = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    f = getattr(metrics, fn)
    if fn == "mae":   # 1e30 fits float32: a finite, exact answer
        assert float(f(pred, target, mask)) == pytest.approx(1e30, rel=1e-6)
        return
    if fn == "ssim_loss":  # computed in float64: finite and in [0, 1]
        v = float(f(pred, target, mask))
        assert 0.0 <= v <= 1.0
        with pytest.raises(ValueError, match=r"pred/target: .*too large"):   # 1e200² overflows float64
            f(pred.double() * 1e170, target.double(), mask)
        return
    if fn == "rmse":  # the MSE (1e60) would overflow float32, the RMSE does not
        assert float(f(pred, target, mask)) == pytest.approx(1e30, rel=1e-6)
        return
    with pytest.raises(ValueError, match=r"pred/target: .*too large"):
        f(pred, target, mask)


def test_large_values_keep_finite_gradients():
    pred = torch.full((1, 1, 4, 4), 1e18, requires_grad=True)
    target = torch.zeros(1, 1, 4, 4)
    mask = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    loss = metrics.mse(pred, target, mask)   # 1e36 < 3.4e38
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pred.grad).all()
    assert float(pred.grad[0, 0, 0, 0]) == pytest.approx(2e18 / 16, rel=1e-6)
