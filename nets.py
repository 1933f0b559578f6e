"""Tiny multilayer perceptrons with hand-written backprop, Adam, and Eq. (7).

Everything here is NumPy, float64 (or float32 by choice: MLP's dtype), and written to be read beside the paper:

    MLP.forward(x)          -> (y, cache)      nothing is kept on the object
    MLP.backward(dy, cache) -> (grads, dx)     grads mirrors MLP.params
    Adam(params).step(grads)                   Kingma & Ba, in place
    soft_update(target, source, tau)           Eq. (7)
    numerical_grad(f, x)                       centred finite differences, to check every backward
    atomic_write(path, write)                  a file that no reader ever sees half-written (save, and the CLI's)

A network's parameters live in one flat vector; ``params["W1"]`` etc. are
*views* into it.  That changes nothing in the maths -- ``params`` reads as an
ordinary ordered dict of arrays -- but it lets Adam and the soft update be a
handful of whole-vector operations instead of a Python loop over layers.
"""

import copy
import functools
import math
import os
import tempfile
import zipfile

import numpy as np


@functools.lru_cache(maxsize=None)
def _layout(shapes):
    """For ((name, shape), ...): each entry's (start, stop) in the flat vector, and its length."""
    spans, offset = [], 0
    for _, shape in shapes:
        spans.append((offset, offset + math.prod(shape)))
        offset = spans[-1][1]
    return tuple(spans), offset


class Params(dict):
    """Ordered ``name -> array`` where every array is a view into ``self.flat``.

    Writing ``params["W1"][0, 0] = 3.0`` changes ``params.flat`` and vice versa.
    Entries come in (weight, bias) pairs, one per layer; ``layers`` lists the pairs.
    """

    def __init__(self, shapes, flat=None, dtype=np.float64):
        """``shapes``: ((name, shape), ...) in layer order; ``flat``: the vector to view (default zeros of dtype)."""
        super().__init__()
        self.shapes = tuple((name, tuple(shape)) for name, shape in shapes)
        spans, size = _layout(self.shapes)
        self.flat = np.zeros(size, dtype=dtype) if flat is None else flat
        for (name, shape), (start, stop) in zip(self.shapes, spans):
            super().__setitem__(name, self.flat[start:stop].reshape(shape))
        views = list(self.values())
        self.layers = list(zip(views[0::2], views[1::2]))  # [(W1, b1), (W2, b2), ...]

    def __setitem__(self, name, value):
        # Assigning must write into the view, never rebind it (that would
        # silently detach the entry from .flat).
        self[name][...] = value

    def __reduce__(self):
        # Pickle (e.g. to a worker process) as (shapes, flat), so that the
        # entries are rebuilt as views of the flat vector, not as copies.
        return Params, (self.shapes, self.flat)

    def zeros_like(self):
        return Params(self.shapes, np.zeros_like(self.flat))

    def copy(self):
        return Params(self.shapes, self.flat.copy())


class MLP:
    """``sizes = [n_in, hidden..., n_out]``; ReLU on hidden layers.

    ``out_activation`` is ``None`` (linear output: the critic) or ``"tanh"``
    (the actor, whose action must lie in [-1, 1], Sec. IV-A).

    Initialisation is PyTorch's default for ``nn.Linear`` (the paper's networks
    were PyTorch ones): every weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    Weights are stored as ``(n_in, n_out)`` so a layer is ``x @ W + b``.

    ``dtype`` float32 (not the paper; the repository's recipe, tooling/recipe.py) keeps the parameters, activations,
    gradients and Adam's moments in float32: the same initial draws, rounded, and matrix products about twice as fast
    at Fetch's size (studies/benchmark.py).  Inputs and output gradients of any dtype are cast to it on the way in.
    """

    def __init__(self, sizes, out_activation=None, rng=None, dtype=np.float64):
        if out_activation not in (None, "tanh"):
            raise ValueError(f"out_activation must be None or 'tanh', got {out_activation!r}")
        if len(sizes) < 2 or any(int(n) < 1 for n in sizes):
            raise ValueError(f"sizes must list at least two positive layer widths, got {sizes!r}")
        self.sizes = [int(n) for n in sizes]
        self.out_activation = out_activation
        self.n_layers = len(self.sizes) - 1
        shapes = []
        for i, (m, n) in enumerate(zip(self.sizes[:-1], self.sizes[1:]), start=1):
            shapes += [(f"W{i}", (m, n)), (f"b{i}", (n,))]
        self.params = Params(shapes, dtype=dtype)
        rng = np.random.default_rng() if rng is None else rng
        for i, m in enumerate(self.sizes[:-1], start=1):
            bound = 1.0 / np.sqrt(m)
            for name in (f"W{i}", f"b{i}"):
                self.params[name] = rng.uniform(-bound, bound, self.params[name].shape)

    def forward(self, x):
        """x: (B, n_in) -> y: (B, n_out), cache for backward."""
        h = x.astype(self.params.flat.dtype, copy=False)  # the network's dtype (float64: x itself, no copy)
        cache = [h]  # the input of every layer, then the output
        for i, (W, b) in enumerate(self.params.layers, start=1):
            z = h @ W  # affine map, (B, n_i): z = h W + b, with the sum and the activation written
            z += b  # into z itself (in place: one big temporary per layer, not three; studies/benchmark.py, Max HER)
            if i < self.n_layers:
                h = np.maximum(z, 0.0, out=z)  # ReLU
            elif self.out_activation == "tanh":
                h = np.tanh(z, out=z)
            else:
                h = z
            cache.append(h)
        return h, cache

    def backward(self, dy, cache, param_grads=True, out=None):
        """dy = dL/dy, (B, n_out) -> (grads like params, dx = dL/dx (B, n_in)).

        ``param_grads=False`` skips dL/dtheta and returns (None, dx): the actor
        update only needs the critic's input gradient.  ``out``, as in NumPy: a
        Params (from ``params.zeros_like()``) to write the gradients into and
        return, instead of a new one.
        """
        grads = None
        dy = dy.astype(self.params.flat.dtype, copy=False)  # the network's dtype (float64: dy itself, no copy)
        if param_grads:
            grads = self.params.zeros_like() if out is None else out
        dz = dy * (1.0 - cache[-1] ** 2) if self.out_activation == "tanh" else dy  # backprop through tanh
        for i in range(self.n_layers, 0, -1):
            h_in = cache[i - 1]
            W = self.params.layers[i - 1][0]
            if param_grads:
                gW, gb = grads.layers[i - 1]
                gW[...] = h_in.T @ dz  # dL/dW = h_in^T dz
                gb[...] = dz.sum(axis=0)  # dL/db = sum of dz over the batch
            dh = dz @ W.T  # backprop through the affine map
            if i > 1:
                dz = dh * (h_in > 0.0)  # backprop through ReLU (h_in = relu(z))
        return grads, dh

    def make_constant(self, c):
        """Make the network output c everywhere (every weight and bias 0 but the last bias): a critic whose Bellman
        errors can be worked out by hand.  Returns the network."""
        self.params.flat[:] = 0.0
        self.params[f"b{self.n_layers}"] = c
        return self

    def copy(self):
        """An independent network with the same parameters (Alg. 1, line 2); anything else on it is shared."""
        other = copy.copy(self)  # the same class and attributes
        other.sizes = list(self.sizes)
        other.params = self.params.copy()
        return other

    def save(self, path):
        """Write the parameters to ``path`` (.npz), atomically."""
        arrays = {name: value for name, value in self.params.items()}
        atomic_write(path, lambda f: np.savez(f, **arrays))

    def load(self, path):
        """Read parameters saved by :meth:`save`; shapes must match this network."""
        try:
            with np.load(path) as data:
                stored = {name: data[name] for name in data.files}
        except FileNotFoundError:
            raise FileNotFoundError(f"no parameter file at {path}") from None
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
            # a truncated or corrupt file: BadZipFile, EOFError or a ValueError from NumPy
            raise ValueError(f"{path} is not a readable .npz parameter file "
                             f"({type(err).__name__}: {err})") from None
        bad = sorted(name for name, value in stored.items()
                     if not (np.issubdtype(value.dtype, np.number) and np.all(np.isfinite(value))))
        if bad:
            raise ValueError(f"{path} holds values that are not finite numbers in {', '.join(bad)}")
        self.load_extra(stored, path)  # takes out what a subclass saved besides the parameters
        expected = {name: shape for name, shape in self.params.shapes}
        got = {name: value.shape for name, value in stored.items()}
        if got != expected:
            raise ValueError(f"{path} holds parameters {got}, but this network "
                             f"(sizes {self.sizes}) needs {expected}")
        for name, value in stored.items():
            self.params[name] = value
        return self

    def load_extra(self, stored, path):
        """Take what a subclass's save() wrote besides the parameters out of ``stored`` (name -> array): nothing here."""


class Adam:
    """Adam (Kingma & Ba, 2015) with bias correction, updating ``params`` in place.

        m <- b1 m + (1 - b1) g          v <- b2 v + (1 - b2) g^2
        m^ = m / (1 - b1^t)             v^ = v / (1 - b2^t)
        theta <- theta - lr m^ / (sqrt(v^) + eps)
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        self.params = params
        self.lr, self.eps = float(lr), float(eps)
        self.b1, self.b2 = (float(b) for b in betas)
        self.m = np.zeros_like(params.flat)
        self.v = np.zeros_like(params.flat)
        self.t = 0

    def step(self, grads):
        g = grads.flat  # one vector holding every layer's gradient
        self.t += 1
        self.m = self.b1 * self.m + (1.0 - self.b1) * g  # m <- b1 m + (1 - b1) g
        self.v = self.b2 * self.v + (1.0 - self.b2) * g ** 2  # v <- b2 v + (1 - b2) g^2
        m_hat = self.m / (1.0 - self.b1 ** self.t)  # m^ = m / (1 - b1^t)
        v_hat = self.v / (1.0 - self.b2 ** self.t)  # v^ = v / (1 - b2^t)
        self.params.flat -= self.lr * m_hat / (np.sqrt(v_hat) + self.eps)  # theta <- theta - lr m^/(sqrt(v^)+eps)


def soft_update(target, source, tau):
    """Eq. (7): theta' <- tau theta + (1 - tau) theta', for every parameter."""
    target.params.flat[:] = tau * source.params.flat + (1.0 - tau) * target.params.flat  # Eq. (7), all layers at once


def numerical_grad(f, x, h=1e-6):
    """Centred finite differences of the scalar f() with respect to the array x, changed in place and restored:
    df/dx_i ~ (f(x + h e_i) - f(x - h e_i)) / 2h, the independent check of every hand-written gradient."""
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        x[i] = old + h
        f_plus = f()
        x[i] = old - h
        f_minus = f()
        x[i] = old
        grad[i] = (f_plus - f_minus) / (2 * h)
    return grad


def rel_error(a, b):
    """The largest relative difference |a - b| / (|a| + |b|) over the entries (1e-8 keeps 0 / 0 at 0)."""
    return np.max(np.abs(a - b) / np.maximum(1e-8, np.abs(a) + np.abs(b)))


def atomic_write(path, write):
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it over ``path`` (os.replace).

    A reader, a crash, an interrupt or a full disk never leaves a half-written ``path``: it holds the old
    contents or the new ones, and the temporary file is removed if ``write`` fails.  An OSError names ``path``.
    """
    path = os.fspath(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".tmp-",
                                   suffix=os.path.basename(path))
    except OSError as err:  # an unwritable folder: name the file being written, not the temporary one
        raise OSError(err.errno, err.strerror, path) from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual mode of a new file
        os.replace(tmp, path)
    except OSError as err:  # a full disk, say: name the file being written, not the temporary one
        os.unlink(tmp)
        raise OSError(err.errno, err.strerror, path) from None
    except BaseException:
        os.unlink(tmp)
        raise


def atomic_write_text(path, text):
    """Write ``text`` (UTF-8) to ``path`` atomically, as :func:`atomic_write`."""
    atomic_write(path, lambda f: f.write(text.encode()))
