"""The TOA / TDOA measurement model and its analytic, sparse Jacobian.

With device parameters in the layout (``model="tdoa-async"``) the model is
``z_ij = (1 + eps_d) (||r_i - s_j|| + o_j) + u_d`` with ``d`` the device of receiver ``i``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .gauge import Layout

__all__ = ["evaluate", "evaluate_devices", "jacobian"]


def evaluate(
    x: np.ndarray, layout: Layout, I: np.ndarray, J: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model values and their gradients for the observed entries ``(I[k], J[k])``.

    Parameters
    ----------
    x : ndarray, shape (layout.size,)
        Packed parameters (see :mod:`.gauge`).
    layout : Layout
    I, J : ndarray of int, shape (K,)
        Receiver and sender index of each observation.

    Returns
    -------
    value : ndarray, shape (K,)
        ``||r_i - s_j||`` (TOA) or ``||r_i - s_j|| + o_j`` (TDOA), metres.
    grad_r : ndarray, shape (K, pr)
        Derivative with respect to the receiver parameters (unitless).
    grad_s : ndarray, shape (K, ps)
        Derivative with respect to the sender position (and offset).
    """
    R, S, o = layout.unpack(x)
    diff = R[I] - S[J]  # (K, d)
    dist = np.sqrt(np.einsum("kd,kd->k", diff, diff))
    safe = np.where(dist > 0, dist, 1.0)
    u = diff / safe[:, None]
    u[dist == 0] = 0.0
    value = dist
    grad_s = -u
    if layout.tdoa:
        value = dist + o[J]
        grad_s = np.column_stack([grad_s, np.ones(len(I))])
    grad_r = u[:, : layout.pr]
    if layout.nq:
        dev = layout.device_array[I]
        du, de = layout.unpack_devices(x)
        f = 1.0 + de[dev]
        value = f * value + du[dev]
        grad_r = grad_r * f[:, None]
        grad_s = grad_s * f[:, None]
    return value, grad_r, grad_s


def evaluate_devices(x: np.ndarray, layout: Layout, I: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Derivatives of the model values with respect to the device parameters, (K, nq).

    Column ``d - 1`` is ``dz / du_d`` (1 on the rows of device ``d``), column
    ``ndev - 1 + d - 1`` (with drift) is ``dz / d eps_d = ||r_i - s_j|| + o_j``.
    """
    K = len(I)
    G = np.zeros((K, layout.nq))
    if not layout.nq:
        return G
    dev = layout.device_array[I]
    rows = np.flatnonzero(dev > 0)
    G[rows, dev[rows] - 1] = 1.0
    if layout.drift:
        R, S, o = layout.unpack(x)
        diff = R[I[rows]] - S[J[rows]]
        base = np.sqrt(np.einsum("kd,kd->k", diff, diff)) + o[J[rows]]
        G[rows, layout.ndev - 2 + dev[rows]] = base
    return G


def jacobian(
    layout: Layout,
    I: np.ndarray,
    J: np.ndarray,
    grad_r: np.ndarray,
    grad_s: np.ndarray,
    weights: np.ndarray | None = None,
    grad_g: np.ndarray | None = None,
) -> sp.csr_matrix:
    """Sparse Jacobian (K, layout.size) of the model, rows optionally scaled by ``weights``.

    Every row has ``pr`` receiver and ``ps`` sender entries (and, with device parameters,
    all ``nq`` device columns, ``grad_g`` of :func:`evaluate_devices`); the column order of
    each row is increasing, so the CSR arrays are built directly.
    """
    K = len(I)
    cols = np.concatenate([layout.receiver_index(I), layout.sender_index(J)], axis=1)
    data = np.concatenate([grad_r, grad_s], axis=1)
    if layout.nq:
        g = np.zeros((K, layout.nq)) if grad_g is None else grad_g
        gcols = np.broadcast_to(layout.ng + np.arange(layout.nq), (K, layout.nq))
        cols = np.concatenate([cols, gcols], axis=1)
        data = np.concatenate([data, g], axis=1)
    if weights is not None:
        data = data * weights[:, None]
    w = cols.shape[1]
    indptr = np.arange(0, K * w + 1, w)
    return sp.csr_matrix((data.ravel(), cols.ravel(), indptr), shape=(K, layout.size))


def sparsity(layout: Layout, I: np.ndarray, J: np.ndarray) -> sp.csr_matrix:
    """The 0/1 sparsity pattern of :func:`jacobian`."""
    K = len(I)
    ones_r = np.ones((K, layout.pr))
    ones_s = np.ones((K, layout.ps))
    return jacobian(layout, I, J, ones_r, ones_s, grad_g=np.ones((K, layout.nq)))
