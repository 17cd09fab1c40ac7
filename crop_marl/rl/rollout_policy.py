"""The rollout's forward pass and action draws in numpy, on the stacked networks' own memory.

In a rollout every step evaluates S tiny actor-critics on a few observations each: (S, n, D + 1)
inputs through :class:`~crop_marl.rl.stacked.StackedActorCritic`'s three stacked layers (with a
critic input of its own, MAPPO's ``state()`` or the full observation, the value nets' first layer
reads (S, n, C + 1) inputs of their own), then one categorical draw per slot. At these sizes the
cost is per call, not arithmetic, and a numpy call costs a fraction of a torch call (no
dispatcher, no autograd bookkeeping), so on the CPU
:class:`RolloutPolicy` computes the step in numpy, reading the parameters through numpy views of
the stack's ``theta`` (the optimizer updates them in place, so the views stay current) and writing
into preallocated buffers.

The tanh and the heads' draw are compiled loops (:func:`crop_marl.rl.fused.tanh_rows`, the one the
stack's own forward pass takes on the CPU, and :func:`crop_marl.rl.fused_rollout.sample_heads`):
numpy's tanh costs about 3 ns a value here, a dozen numpy calls drew the actions.

The arithmetic is torch's up to rounding: numpy's BLAS sums the products in its own order, so
logits and values differ from :meth:`~crop_marl.rl.stacked.StackedActorCritic.forward`'s by a few
float32 ulps (tests/test_batched_rollout.py bounds it), and a draw whose uniform lies within that
distance of a cumulative probability can take the neighbouring action (about once in 10⁷ draws).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import fused, fused_rollout
from .stacked import StackedActorCritic


class RolloutPolicy:
    """A CPU stack's rollout step in numpy.

    Args:
        stack: the S actor-critics (on the CPU; their parameters are read, never copied).
        n: observations per run and step (the slots).
    """

    def __init__(self, stack: StackedActorCritic, n: int):
        if stack.device.type != "cpu":
            raise ValueError(f"RolloutPolicy needs a CPU stack, got device {stack.device}")
        S, H, A = stack.S, stack.H, stack.A
        self.stack = stack
        self.S, self.H, self.A, self.n = S, H, A, n
        self.w1, self.w2, self.w3 = (w.detach().numpy() for w in (stack.w1, stack.w2, stack.w3))
        # the value nets' own first layer (S, C + 1, H) when the critic reads an input of its own
        self.w1v = None if stack.w1v is None else stack.w1v.detach().numpy()
        # first layers' products: both nets' at once (S, n, 2H), or each its own (2, S, n, H)
        self._pre1 = np.empty((S, n, 2 * H) if self.w1v is None else (2, S, n, H), np.float32)
        self._h1 = np.ones((2 * S, n, H + 1), dtype=np.float32)  # last column: the bias input
        self._pre2 = np.empty((2 * S, n, H), dtype=np.float32)
        self._h2 = np.ones((2 * S, n, H + 1), dtype=np.float32)
        # fused.tanh_rows's views, as in the stack's own forward pass
        self._tanh1 = fused.tanh_rows_of(self._pre1, self._h1)
        self._tanh2 = fused.tanh_rows_of(self._pre2, self._h2)

    def act(
        self,
        x: NDArray[np.float32],
        uniforms: NDArray[np.float32],
        critic_x: NDArray[np.float32] | None = None,
    ) -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float32]]:
        """Actions, their log-probabilities and the values of one step.

        Args:
            x: (S, n, D + 1) float32 observations with a last column of ones.
            uniforms: (S, n) float32 in [0, 1), one per draw (inverse CDF, as the torch path's
                ``_sample``).
            critic_x: (S, n, C + 1) float32 critic inputs with a last column of ones; needed
                exactly when the stack's critic reads an input of its own.

        Returns:
            actions (S, n) int64, log_probs (S, n) and values (S, n) float32 (fresh arrays).
        """
        S = self.S
        if self.w1v is None:
            np.matmul(x, self.w1, out=self._pre1)  # (S, n, 2H): both nets' first layers
        else:
            if critic_x is None:
                raise ValueError("this stack's critic reads an input of its own: pass critic_x")
            np.matmul(x, self.w1, out=self._pre1[0])  # (S, n, H) each
            np.matmul(critic_x, self.w1v, out=self._pre1[1])
        fused.tanh_rows(*self._tanh1)
        np.matmul(self._h1, self.w2, out=self._pre2)
        fused.tanh_rows(*self._tanh2)
        actions = np.empty((S, self.n), dtype=np.int64)
        log_probs = np.empty((S, self.n), dtype=np.float32)
        values = np.empty((S, self.n), dtype=np.float32)
        fused_rollout.sample_heads(self._h2, self.w3, uniforms, actions, log_probs, values)
        return actions, log_probs, values


__all__ = ["RolloutPolicy"]
