"""A simulated second device on the CPU, to run the ``device=cuda`` code paths where no GPU is.

Inside :class:`SimulatedDevice`, ``cpu:1`` plays the GPU: a tensor created with
``device=cpu:1``, moved there by ``.to(...)``/``Module.to(...)``, or computed from such a tensor
is *resident* (marked with an attribute; its ``.device`` reads ``cpu:1``), every other tensor is on
the host. The arithmetic is the CPU's, so a run on ``cpu:1`` must give bit for bit the CPU's
numbers. What CUDA refuses is refused here too, with the function and the line:

* an operation mixing resident tensors with host tensors of one or more dimensions (CUDA
  accepts 0-dim CPU scalars beside CUDA tensors, and CPU index tensors for indexing a CUDA
  tensor; so does this);
* ``.numpy()`` of a resident tensor (MuJoCo fed from the GPU).

Transfers are the explicit ones: ``.to(device)``, ``.cpu()``, ``copy_`` (across devices),
``torch.save`` after :func:`nmdp_torch.checkpoint.to_host`. Gradients live with their leaves
(``autograd.grad`` results and ``.grad`` are resident when the leaf is).

Blind spots, stated: operations inside torch.func transforms (jvp, vmap, jacrev) see
functorch's wrapper tensors and are not checked; C++-internal tensor creation (autograd's
backward) is inferred from the leaves, not watched; CUDA-only behaviour (asynchrony, memory,
kernels' own rounding) is not simulated.
"""

from __future__ import annotations

import traceback

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten, tree_map

SIM = torch.device("cpu", 1)
_FLAG = "_simulated_resident"


class DeviceMixError(RuntimeError):
    pass


def resident(t) -> bool:
    return isinstance(t, torch.Tensor) and getattr(t, _FLAG, False)


def _mark(t, on: bool = True):
    if isinstance(t, torch.Tensor):
        try:
            setattr(t, _FLAG, on)
        except (AttributeError, RuntimeError):      # a functorch wrapper takes no attributes
            pass
    return t


def _is_sim(device) -> bool | None:
    """True: the simulated device; False: the host; None: not given."""
    if device is None:
        return None
    d = torch.device(device) if not isinstance(device, torch.device) else device
    return d.type == "cpu" and d.index == 1


def _wrapped(t) -> bool:
    try:
        return torch._C._functorch.is_functorch_wrapped_tensor(t)
    except AttributeError:
        return False


FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.linspace, torch.logspace,
             torch.eye, torch.tensor, torch.as_tensor, torch.randn, torch.rand, torch.randint, torch.randperm,
             torch.scalar_tensor, torch.empty_strided, torch.zeros_like, torch.ones_like, torch.empty_like,
             torch.full_like, torch.rand_like, torch.randn_like}
TRANSFERS = {torch.Tensor.to, torch.Tensor.cpu, torch.Tensor.cuda}
#: self may be resident and the index tensors on the host (CUDA allows it)
INDEXING = {torch.Tensor.__getitem__, torch.Tensor.__setitem__, torch.Tensor.index_select, torch.index_select,
            torch.Tensor.index_put_, torch.Tensor.index_add_, torch.Tensor.index_add, torch.index_add,
            torch.Tensor.gather, torch.gather, torch.Tensor.take, torch.take}
_GETTERS = {"device", "grad", "data", "is_cuda"}
#: calls that take tensors of two devices by design (metadata, cross-device copies)
MIXED_OK = {torch._has_compatible_shallow_copy_type, torch.Tensor.copy_}


class SimulatedDevice(TorchFunctionMode):
    """``with SimulatedDevice() as sim:`` — raise :class:`DeviceMixError` at the first mix (also
    kept in ``sim.errors``); ``sim.calls`` counts the checked calls with a resident argument."""

    def __init__(self):
        super().__init__()
        self.errors: list[str] = []
        self.calls = 0

    def _fail(self, what: str):
        where = "".join(traceback.format_list([f for f in traceback.extract_stack()[:-2]
                                               if "/nmdp_torch/" in f.filename][-3:]))
        msg = f"{what}\n{where}"
        self.errors.append(msg)
        raise DeviceMixError(msg)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        # ---- properties: a resident tensor says it is on cpu:1; its grad and data are too
        owner = getattr(func, "__self__", None)
        prop = getattr(owner, "__name__", None) if name in ("__get__", "__set__") else None
        if prop in _GETTERS and name == "__get__":
            out = func(*args, **kwargs)
            t = args[0]
            if prop == "device" and resident(t):
                return SIM
            if prop in ("grad", "data") and resident(t) and isinstance(out, torch.Tensor):
                _mark(out)
            return out
        if prop == "data" and name == "__set__":
            out = func(*args, **kwargs)
            _mark(args[0], resident(args[1]))
            return out
        # ---- explicit transfers
        if func in TRANSFERS:
            return self._transfer(func, args, kwargs)
        if func in MIXED_OK:
            return func(*args, **kwargs)                  # across devices by design; dst keeps its place
        # ---- factories: resident iff asked for cpu:1 (or *_like of a resident tensor, no device given)
        if func in FACTORIES:
            where = _is_sim(kwargs.get("device"))
            if where is None and name.endswith("_like"):
                where = resident(args[0])
            out = func(*args, **kwargs)
            return tree_map(lambda t: _mark(t, bool(where)) if isinstance(t, torch.Tensor) else t, out)
        # ---- autograd: gradients live with their leaves
        if func is torch.autograd.grad:
            out = func(*args, **kwargs)
            inputs = kwargs.get("inputs", args[1] if len(args) > 1 else None)
            inputs = (inputs,) if isinstance(inputs, torch.Tensor) else tuple(inputs)
            for g, x in zip(out, inputs):
                if g is not None:
                    _mark(g, resident(x))
            return out
        # ---- foreach ops: CUDA groups the lists by device, so only entry i of each list must agree
        if name.startswith("_foreach_"):
            return self._foreach(func, args, kwargs)
        # ---- everything else: no mixing; results resident iff an argument is
        leaves, _ = tree_flatten((args, kwargs))
        tensors = [t for t in leaves if isinstance(t, torch.Tensor)]
        res = [t for t in tensors if resident(t)]
        if res and not any(_wrapped(t) for t in tensors):
            self.calls += 1
            if func is torch.Tensor.numpy or name == "numpy":
                self._fail(f"{name}: a resident tensor to numpy (CUDA refuses: .cpu() first)")
            host = [t for t in tensors if not resident(t) and t.dim() > 0]
            if func in INDEXING and resident(args[0]):
                # host index tensors are fine; so is a host value assigned into a slice (a copy)
                value = args[2] if func is torch.Tensor.__setitem__ and len(args) > 2 else None
                host = [t for t in host if t.dtype not in (torch.long, torch.int, torch.bool) and t is not value]
            if host:
                shapes = ", ".join(str(tuple(t.shape)) for t in host[:3])
                self._fail(f"{getattr(func, '__qualname__', name)}: resident tensors mixed with host "
                           f"tensor(s) of shape {shapes} (CUDA: 'Expected all tensors to be on the same device')")
        out = func(*args, **kwargs)
        if res:
            tree_map(lambda t: _mark(t) if isinstance(t, torch.Tensor) else t, out)
        return out

    def _foreach(self, func, args, kwargs):
        lists = [a for a in (*args, *kwargs.values()) if isinstance(a, (list, tuple))]
        n = len(lists[0]) if lists else 0
        flags = []
        for i in range(n):
            group = [l[i] for l in lists if i < len(l) and isinstance(l[i], torch.Tensor)]
            if any(_wrapped(t) for t in group):
                flags.append(False)
                continue
            on = [t for t in group if resident(t)]
            if on:
                self.calls += 1
                host = [t for t in group if not resident(t) and t.dim() > 0]
                if host:
                    self._fail(f"{func.__name__}: entry {i} mixes resident and host tensors of shape "
                               f"{tuple(host[0].shape)}")
            flags.append(bool(on))
        out = func(*args, **kwargs)
        if isinstance(out, (list, tuple)):
            for t, f in zip(out, flags):
                _mark(t, f)
        return out

    def _transfer(self, func, args, kwargs):
        t = args[0]
        if func is torch.Tensor.cpu:
            target = False
        elif func is torch.Tensor.cuda:
            target = True
        else:
            rest = args[1:]
            if rest and isinstance(rest[0], torch.Tensor):          # x.to(other)
                target = resident(rest[0])
                args, kwargs = (t, rest[0].dtype, *rest[1:]), kwargs
            else:
                device, _, _, _ = torch._C._nn._parse_to(*rest, **kwargs)
                target = _is_sim(device)
        if func is torch.Tensor.cuda:
            out = t.to(SIM)
        else:
            out = func(*args, **kwargs)
        if target is None:                      # a dtype change: stays where it is
            if out is not t:
                _mark(out, resident(t))
            return out
        if not target and resident(t):
            # to the host: a new tensor object (the resident one keeps its mark); clone keeps autograd
            out = out.clone() if out is t else out
            return _mark(out, False)
        if target and out is t:
            out = t.view_as(t)
        return _mark(out, bool(target))
