"""Adam and a plateau step schedule for the registration loops, without ``torch.optim``.

``torch.optim.Adam``'s constructor imports ``torch._dynamo`` (about 1.3 s of CPU on the
development machine, paid by every new process: each CLI call, each batch worker). The
registration and the affine stage need only plain Adam and a halving of the step when the loss
stalls, so this module writes both with the same arithmetic as torch's single-tensor Adam
(``foreach=False``, the CPU default; ``amsgrad=False``, no weight decay) and
``ReduceLROnPlateau(mode="min", threshold_mode="rel", cooldown=0)``: the iterates are bitwise
equal to torch's (tested against them).

>>> p = torch.zeros(2, requires_grad=True)
>>> opt = Adam([{"params": [p], "lr": 0.1}])
>>> def closure():
...     opt.zero_grad()
...     loss = ((p - 1.0) ** 2).sum()
...     loss.backward()
...     return loss
>>> float(opt.step(closure)), [round(v, 6) for v in p.tolist()]  # the first step is lr * sign(grad)
(2.0, [0.1, 0.1])
"""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch

__all__ = ["Adam", "ReduceOnPlateau"]


class Adam:
    """Adam (Kingma & Ba) on groups of tensors, ``torch.optim.Adam``'s update exactly.

    Args:
        groups: ``[{"params": [tensors], "lr": float}, ...]`` (a list of tensors: one group).
        lr: the step of groups that do not set one; betas, eps: as in ``torch.optim.Adam``.

    ``param_groups`` holds the groups (their ``"lr"`` may be changed between steps);
    :meth:`step` takes an optional closure (re-evaluating the loss with gradients) and returns
    its value.
    """

    def __init__(self, groups: Sequence[Any], lr: float = 1e-3, betas: Sequence[float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        groups = list(groups)
        if groups and isinstance(groups[0], torch.Tensor):
            groups = [{"params": groups}]
        if not groups:
            raise ValueError("groups: no parameters to optimise")
        self.param_groups: List[Dict[str, Any]] = []
        for g in groups:
            if not isinstance(g, dict) or "params" not in g:
                raise TypeError("groups: expected tensors or dicts with a 'params' list")
            params = list(g["params"])
            if not all(isinstance(p, torch.Tensor) and p.requires_grad for p in params):
                raise ValueError("groups: every parameter must be a tensor that requires grad")
            self.param_groups.append({"params": params, "lr": float(g.get("lr", lr))})
        self.beta1, self.beta2 = (float(b) for b in betas)
        self.eps = float(eps)
        self._state: Dict[int, List[Any]] = {}  # id(param) -> [step, exp_avg, exp_avg_sq]

    def zero_grad(self) -> None:
        """Forget the gradients (set them to ``None``, as torch's default)."""
        for g in self.param_groups:
            for p in g["params"]:
                p.grad = None

    def step(self, closure: Optional[Callable[[], torch.Tensor]] = None) -> Optional[torch.Tensor]:
        """One Adam step of every parameter with a gradient (after ``closure()`` when given)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        b1, b2 = self.beta1, self.beta2
        with torch.no_grad():
            for g in self.param_groups:
                lr = g["lr"]
                for p in g["params"]:
                    if p.grad is None:
                        continue
                    st = self._state.get(id(p))
                    if st is None:
                        st = self._state[id(p)] = [0.0, torch.zeros_like(p, memory_format=torch.preserve_format),
                                                   torch.zeros_like(p, memory_format=torch.preserve_format)]
                    st[0] += 1.0
                    step, m, v = st
                    grad = p.grad
                    m.lerp_(grad, 1 - b1)
                    v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
                    step_size = lr / (1 - b1 ** step)
                    denom = (v.sqrt() / (1 - b2 ** step) ** 0.5).add_(self.eps)
                    p.addcdiv_(m, denom, value=-step_size)
        return loss


class ReduceOnPlateau:
    """Multiply every group's ``lr`` by ``factor`` when the loss has not improved by
    ``threshold`` (relative) for more than ``patience`` steps (``ReduceLROnPlateau``'s rule with
    ``mode="min"``, ``threshold_mode="rel"``, no cooldown, ``min_lr=0``, ``eps=1e-8``).

    >>> opt = Adam([torch.zeros(1, requires_grad=True)], lr=1.0)
    >>> sched = ReduceOnPlateau(opt, factor=0.5, patience=1)
    >>> for v in (3.0, 3.0, 3.0):
    ...     sched.step(v)
    >>> opt.param_groups[0]["lr"]
    0.5
    """

    def __init__(self, optimizer: Adam, factor: float = 0.1, patience: int = 10, threshold: float = 1e-4) -> None:
        if not 0.0 < factor < 1.0:
            raise ValueError(f"factor: expected a number in (0, 1), got {factor!r}")
        self.optimizer = optimizer
        self.factor, self.patience, self.threshold = float(factor), int(patience), float(threshold)
        self.best = math.inf
        self.num_bad = 0

    def step(self, value: float) -> None:
        """Record the loss ``value`` of the current step."""
        current = float(value)
        if current < self.best * (1.0 - self.threshold):
            self.best, self.num_bad = current, 0
        else:
            self.num_bad += 1
        if self.num_bad > self.patience:
            for g in self.optimizer.param_groups:
                old = float(g["lr"])
                new = max(old * self.factor, 0.0)
                if old - new > 1e-8:
                    g["lr"] = new
            self.num_bad = 0
