"""torchppm._optim: Adam and the plateau schedule give torch.optim's iterates bitwise."""
import subprocess
import sys

import pytest
import torch

from torchppm._optim import Adam, ReduceOnPlateau


def _problem(seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(6, 6, generator=g, dtype=torch.float64)
    b = torch.randn(6, 2, generator=g, dtype=torch.float64)
    x0 = torch.randn(6, 2, generator=g, dtype=torch.float64)
    y0 = torch.randn(2, 3, generator=g, dtype=torch.float64)
    return A, b, x0, y0


@pytest.mark.parametrize("seed", [0, 1])
def test_adam_and_plateau_match_torch_bitwise(seed):
    A, b, x0, y0 = _problem(seed)

    def run(make_opt, make_sched):
        x, y = x0.clone().requires_grad_(True), y0.clone().requires_grad_(True)
        opt = make_opt([{"params": [x], "lr": 0.5}, {"params": [y], "lr": 1.0}])
        sched = make_sched(opt)
        out = []
        for it in range(120):
            def closure():
                opt.zero_grad()
                loss = ((A @ x - b) ** 2).sum() + (y ** 2).sum() * 0.1 + (it % 7) * 1e-3
                loss.backward()
                return loss
            v = float(opt.step(closure))
            sched.step(v)
            out.append((v, x.detach().clone(), y.detach().clone(), [g["lr"] for g in opt.param_groups]))
        return out

    ours = run(lambda gr: Adam(gr, eps=1e-4), lambda o: ReduceOnPlateau(o, factor=0.5, patience=3, threshold=1e-4))
    ref = run(lambda gr: torch.optim.Adam(gr, eps=1e-4),
              lambda o: torch.optim.lr_scheduler.ReduceLROnPlateau(o, factor=0.5, patience=3, threshold=1e-4))
    assert any(r[3] != ref[0][3] for r in ref)  # the schedule did halve the step in this run
    for (v, x, y, lr), (rv, rx, ry, rlr) in zip(ours, ref):
        assert v == rv and lr == rlr
        assert torch.equal(x, rx) and torch.equal(y, ry)


def test_adam_skips_parameters_without_gradient_and_checks_groups():
    p, q = torch.zeros(2, requires_grad=True), torch.ones(2, requires_grad=True)
    opt = Adam([p, q], lr=0.5)
    p.sum().backward()
    opt.step()
    assert torch.equal(q.detach(), torch.ones(2)) and bool((p.detach() < 0).all())
    with pytest.raises(ValueError, match="groups"):
        Adam([])
    with pytest.raises(ValueError, match="groups"):
        Adam([torch.zeros(2)])
    with pytest.raises(TypeError, match="groups"):
        Adam([{"lr": 1.0}])
    with pytest.raises(ValueError, match="factor"):
        ReduceOnPlateau(opt, factor=1.5)


def test_registration_does_not_import_dynamo():
    # torch.optim.Adam's constructor imports torch._dynamo (~1.3 s per process); a registration
    # with the default Adam must not
    code = ("import sys, torch; import torchppm as ppm; img = torch.rand(1, 24, 24, generator="
            "torch.Generator().manual_seed(0)); ppm.register(img, img.roll(1, -1), metric='ssd', grid=5, "
            "levels=2, max_iter=5, init='affine'); print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
