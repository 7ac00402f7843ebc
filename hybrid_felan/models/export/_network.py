"""NumPy twins of the torch networks: activations with their slopes, and stacked block-diagonal MLPs.

Several small networks (one per chain, and FeLaN's all-joint composite network) are stacked into one
block-diagonal network whose first layer reads the joint vector directly, so the Python call count does not
grow with the number of chains. Derivatives follow the Lagrangian recipe: one forward pass with one tangent
(``ẏ = (∂y/∂q) q̇``) and one reverse pass of cotangents (``(∂y/∂q)ᵀ ȳ``); the Jacobian is never formed.
"""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError, unknown_name_error

__all__ = ["NUMPY_ACTIVATIONS", "softplus_and_slope", "StackedMLP", "block_diag", "mv", "as_numpy"]

SOFTPLUS_THRESHOLD = 20.0  # torch.nn.Softplus: x itself above the threshold (slope 1)


def softplus_and_slope(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(softplus(x), sigmoid(x))``: torch's ``softplus`` (beta 1, threshold 20: x itself above) and its slope."""
    if x.size and x.max() > SOFTPLUS_THRESHOLD:  # rare: torch's linear branch
        e = np.exp(np.minimum(x, SOFTPLUS_THRESHOLD))
        big = x > SOFTPLUS_THRESHOLD
        return np.where(big, x, np.log1p(e)), np.where(big, 1.0, e / (1.0 + e))
    e = np.exp(x)
    return np.log1p(e), e / (e + 1.0)


def _tanh_and_slope(x):
    t = np.tanh(x)
    return t, 1.0 - t * t


def _sigmoid_and_slope(x):
    s = 0.5 * (1.0 + np.tanh(0.5 * x))  # = 1 / (1 + e^-x), without overflow
    return s, s * (1.0 - s)


def _relu_and_slope(x):
    pos = x > 0
    return np.where(pos, x, 0.0), pos.astype(float)


def _elu_and_slope(x):
    e = np.exp(np.minimum(x, 0.0))
    pos = x > 0
    return np.where(pos, x, e - 1.0), np.where(pos, 1.0, e)


def _silu_and_slope(x):
    s = 0.5 * (1.0 + np.tanh(0.5 * x))
    return x * s, s * (1.0 + x * (1.0 - s))


#: activation name -> ``f(z) -> (value, slope)``, the twins of ``hybrid_felan.models.lagrangian.ACTIVATIONS``
NUMPY_ACTIVATIONS = {"softplus": softplus_and_slope, "tanh": _tanh_and_slope, "relu": _relu_and_slope,
                     "elu": _elu_and_slope, "silu": _silu_and_slope, "sigmoid": _sigmoid_and_slope}


def as_numpy(tensor) -> np.ndarray:
    """A float64 NumPy copy of a torch tensor (read through its own methods: this module never imports torch)."""
    return np.array(tensor.detach().cpu().double().numpy(), dtype=float)


def mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Matrix-vector products ``A x`` of stacks: (..., m, n) and (..., n) -> (..., m)."""
    return A @ x if x.ndim == 1 else (A @ x[..., None])[..., 0]


def block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    """Dense block-diagonal matrix of 2-D blocks (``scipy.linalg.block_diag`` without the import)."""
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


class StackedMLP:
    """Several MLPs of equal depth evaluated as one block-diagonal network on a shared input vector.

    Parameters
    ----------
    networks : list of (layers, columns)
        ``layers``: ``[(W (out, in), b (out,)), ...]`` of one network (linear output layer, the activation
        between layers); ``columns``: the entries of the shared input that network reads, in its order.
    n_in : int
        Size of the shared input (joint positions, (N, n_in)).
    activation : str
        One of :data:`NUMPY_ACTIVATIONS`.

    Attributes
    ----------
    offsets : list of int
        Where each network's outputs start in the stacked output (the networks in the given order).
    n_out : int
    """

    def __init__(self, networks: list, n_in: int, activation: str):
        if activation not in NUMPY_ACTIVATIONS:
            raise unknown_name_error("activation", activation, NUMPY_ACTIVATIONS, ConfigError)
        if not networks:
            raise ConfigError("a stacked network needs at least one network")
        depth = {len(layers) for layers, _ in networks}
        if len(depth) != 1:
            raise ConfigError(f"stacked networks must have the same number of layers, got {sorted(depth)}")
        self.activation = activation
        self._act = NUMPY_ACTIVATIONS[activation]
        self.n_in = int(n_in)
        n_layers = depth.pop()
        layers = []
        for k in range(n_layers):
            W = block_diag([np.asarray(net[k][0], float) for net, _ in networks])
            b = np.concatenate([np.asarray(net[k][1], float) for net, _ in networks])
            layers.append((W, b))
        # fold each network's input columns into the first layer: the stack reads the shared input directly
        W0 = np.zeros((layers[0][0].shape[0], self.n_in))
        row = 0
        for net, cols in networks:
            w = np.asarray(net[0][0], float)
            cols = np.asarray(cols, dtype=int)
            if w.shape[1] != cols.size:
                raise ConfigError(f"a network reads {w.shape[1]} inputs but {cols.size} columns were given")
            W0[row:row + w.shape[0], cols] += w
            row += w.shape[0]
        layers[0] = (W0, layers[0][1])
        self.weights = [W for W, _ in layers]
        self.biases = [b for _, b in layers]
        self.weights_T = [np.ascontiguousarray(W.T) for W in self.weights]
        self.offsets = list(np.cumsum([0] + [net[-1][0].shape[0] for net, _ in networks])[:-1])
        self.n_out = int(self.weights[-1].shape[0])

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Outputs (..., n_out) at inputs x (..., n_in)."""
        act = self._act
        for WT, b in zip(self.weights_T[:-1], self.biases[:-1]):
            x = act(x @ WT + b)[0]
        return x @ self.weights_T[-1] + self.biases[-1]

    def forward_tangent(self, x: np.ndarray, xd: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
        """Outputs ``y`` (..., n_out), their tangent ``ẏ = (∂y/∂x) ẋ`` and the activation slopes (kept for
        :meth:`reverse`), from inputs ``x`` and a tangent ``ẋ`` (..., n_in)."""
        act = self._act
        slopes = []
        for WT, b in zip(self.weights_T[:-1], self.biases[:-1]):
            x, s = act(x @ WT + b)
            xd = s * (xd @ WT)
            slopes.append(s)
        WT = self.weights_T[-1]
        return x @ WT + self.biases[-1], xd @ WT, slopes

    def reverse(self, ybar: np.ndarray, slopes: list) -> np.ndarray:
        """``(∂y/∂x)ᵀ ȳ`` at the point of ``slopes``: one cotangent per sample (``ȳ`` of the samples' shape,
        (..., n_out) -> (..., n_in)) or several ((..., C, n_out) -> (..., C, n_in))."""
        W = self.weights
        several = bool(slopes) and ybar.ndim == slopes[0].ndim + 1
        g = ybar @ W[-1]
        for k in range(len(slopes) - 1, -1, -1):
            g = (g * (slopes[k][..., None, :] if several else slopes[k])) @ W[k]
        return g
