"""S actor-critics of SB3's ``MlpPolicy`` as stacked parameters, and PPO/A2C updates over all S.

SB3's ``MlpPolicy`` for a discrete action space (what every run here trains) is two separate MLPs
on the flattened float observation: a policy net ``D → 64 → 64`` (tanh) with an action head
``64 → A`` (logits of a categorical), and a value net ``D → 64 → 64`` (tanh) with a value head
``64 → 1``. :class:`StackedActorCritic` holds S such parameter sets and evaluates all of them in a
few batched matrix products, so one Python-level step costs about the same for 1 run as for 8.

Layout (all in one flat float tensor ``theta``; biases ride as an extra input row fed a constant 1,
so every layer is one ``bmm``):

- ``w1``: ``(S, D + 1, 2H)``, columns ``[:H]`` the policy net's first layer, ``[H:]`` the value
  net's, the last row their biases;
- ``w2``: ``(2S, H + 1, H)``, nets ``[:S]`` the policy nets' second layers, ``[S:]`` the value
  nets';
- ``w3``: ``(2S, H + 1, A)``, ``[:S]`` the action heads, ``[S:]`` the value heads in column 0
  (the other columns stay exactly 0: nothing reads them, so their gradient is 0 and neither Adam
  nor RMSprop moves them).

With a ``critic_dim`` C (a critic that reads an input of its own: the env's state, or the full
observation, see :mod:`crop_marl.rl.batched`), ``w1`` holds the policy nets' first layers alone,
``(S, D + 1, H)``, and ``w1v`` ``(S, C + 1, H)`` the value nets' (laid out after ``w1``); the
passes and updates then take the critic's input beside the observation
(:attr:`Rollout.critic_obs`), and only the actor goes to and from an SB3 policy.

Weights are stored ``(in, out)`` (the transpose of ``torch.nn.Linear.weight``). Gradients are
computed by hand into ``grad`` (same layout), without autograd: the per-op overhead of autograd
and ``torch.optim`` is most of an SB3 minibatch step at these sizes. :func:`ppo_update` and
:func:`a2c_update` are SB3's ``PPO.train()`` and ``A2C.train()`` for each run independently
(tests/test_stacked.py checks them against SB3 to float tolerance).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray

from . import fused

HIDDEN = 64
"""SB3's default ``net_arch`` for on-policy algorithms: ``dict(pi=[64, 64], vf=[64, 64])``."""


def _constant(value: float, device: torch.device) -> torch.Tensor:
    """``value`` as a 0-dim float32 tensor on ``device``: a Python number in a torch op is
    wrapped and cast on every call (about 2 µs at these sizes), a tensor of the op's dtype is
    not; the results are the same bits (the number is cast to float32 either way)."""
    return torch.tensor(value, dtype=torch.float32, device=device)


class _Constants(NamedTuple):
    one: torch.Tensor
    two: torch.Tensor
    minus_one: torch.Tensor
    clip_eps: torch.Tensor


@functools.cache
def _constants(device: torch.device) -> _Constants:
    """The updates' constants on ``device`` (made once per device)."""
    return _Constants(*(_constant(v, device) for v in (1.0, 2.0, -1.0, 1e-6)))


class StackedActorCritic:
    """S parameter sets of SB3's ``MlpPolicy`` (see the module docstring for the layout).

    Args:
        n_runs: S.
        obs_dim: D, the flattened observation size.
        n_actions: A, the size of the ``Discrete`` action space.
        device: where the parameters live.
        critic_dim: None (the critic reads the observation, SB3's ``MlpPolicy``), or C, the size
            of a critic input of its own (a centralised or asymmetric critic): the value nets'
            first layers are then ``w1v`` (S, C + 1, H) and ``w1`` is the policy nets' alone
            (S, D + 1, H); the passes take the critic's input beside the observation.
        native_kernels: let the updates use faster kernels that round otherwise (see
            :attr:`native_kernels`); False keeps the arithmetic whose bits
            ``deterministic = "portable"`` pins.

    Attributes:
        native_kernels: whether :meth:`backward` takes tanh's derivative in torch's one
            ``tanh_backward`` kernel (one pass, against a product and an ``addcmul``) and the
            updates' log-softmax runs along the heads' own (S, A, n) layout (one kernel, against
            a logsumexp over a strided last dim). On the CPU (:attr:`fused`) the updates'
            elementwise work between the products (the hidden layers' tanh, the losses'
            gradients, the logged figures, the gradient clipping, RMSprop's step) runs instead
            as the compiled loops of :mod:`crop_marl.rl.fused`, one call each. Each agrees with
            the portable path to float32 rounding, so a run's numbers are the same up to
            rounding, not the same bits.

    Parameters start at zero: load each run's from an SB3 policy with :meth:`load_sb3`.
    """

    def __init__(
        self,
        n_runs: int,
        obs_dim: int,
        n_actions: int,
        device: str | torch.device,
        critic_dim: int | None = None,
        native_kernels: bool = False,
    ):
        self.S, self.D, self.A, self.H = n_runs, obs_dim, n_actions, HIDDEN
        self.C = critic_dim
        self.native_kernels = native_kernels
        self.device = torch.device(device)
        S, D, A, H = n_runs, obs_dim, n_actions, HIDDEN
        if critic_dim is None:
            self.shapes = {"w1": (S, D + 1, 2 * H)}
        else:
            self.shapes = {"w1": (S, D + 1, H), "w1v": (S, critic_dim + 1, H)}
        self.shapes.update({"w2": (2 * S, H + 1, H), "w3": (2 * S, H + 1, A)})
        self.sizes = {k: math.prod(v) for k, v in self.shapes.items()}
        total = sum(self.sizes.values())
        self.theta = torch.zeros(total, device=self.device)
        self.grad = torch.zeros(total, device=self.device)
        views, grads = self._named_views(self.theta), self._named_views(self.grad)
        self.w1, self.w2, self.w3 = views["w1"], views["w2"], views["w3"]
        self.g1, self.g2, self.g3 = grads["w1"], grads["w2"], grads["w3"]
        self.w1v, self.g1v = views.get("w1v"), grads.get("w1v")
        self._grad_blocks = self.run_blocks(self.grad)  # what every clip_grad_norm reads
        self.fused = native_kernels and self.device.type == "cpu"
        """Whether the updates' elementwise work runs in :mod:`crop_marl.rl.fused`."""
        if self.fused:
            # (offset, k, m) of each (k, S, m) run block of theta's layout, for fused's loops
            self.block_table = np.array(
                [[offset, block.shape[0], block.shape[2]] for offset, block in zip(
                    np.cumsum([0, *self.sizes.values()])[:-1], self._grad_blocks, strict=True
                )],
                dtype=np.int64,
            )  # fmt: skip
            self.theta_array, self.grad_array = self.theta.numpy(), self.grad.numpy()
            self._norms = np.empty(S, dtype=np.float32)
        # the weight views the passes read (views of theta, which is updated in place)
        self._w3_T = self.w3.transpose(1, 2)
        self._w3_tanh_T = self.w3[:, : self.H].transpose(1, 2)
        self._w2_tanh_T = self.w2[:, : self.H].transpose(1, 2)
        self._buffers: dict[int, dict[str, torch.Tensor]] = {}

    def _named_views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        out, start = {}, 0
        for key, shape in self.shapes.items():
            out[key] = flat[start : start + self.sizes[key]].view(shape)
            start += self.sizes[key]
        return out

    def _views(self, flat: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``flat``'s (w1, w2, w3) views (w1: the policy nets' first layers alone with a critic
        input of its own)."""
        views = self._named_views(flat)
        return views["w1"], views["w2"], views["w3"]

    def run_blocks(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """``flat`` (laid out as ``theta``) as blocks whose dim 1 is the run: (k, S, n)."""
        S = self.S
        k = {"w1": 1, "w1v": 1, "w2": 2, "w3": 2}
        return [v.view(k[name], S, -1) for name, v in self._named_views(flat).items()]

    # -- SB3 policies in and out ---------------------------------------------------------------

    def _sb3_pairs(self, s: int, policy: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(our view, SB3 tensor in our orientation) for every parameter of run ``s`` that the
        SB3 policy holds (with a critic input of its own: the actor's alone)."""
        H = self.H
        pi, vf = policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net
        if len(pi) != 4 or len(vf) != 4:
            raise ValueError("the SB3 policy is not MlpPolicy's default 64x64 tanh architecture")
        pairs = [
            (self.w1[s, :-1, :H], pi[0].weight.T),
            (self.w1[s, -1, :H], pi[0].bias),
            (self.w2[s, :-1], pi[2].weight.T),
            (self.w2[s, -1], pi[2].bias),
            (self.w3[s, :-1], policy.action_net.weight.T),
            (self.w3[s, -1], policy.action_net.bias),
        ]
        if self.C is None:
            pairs += [
                (self.w1[s, :-1, H:], vf[0].weight.T),
                (self.w1[s, -1, H:], vf[0].bias),
                *self._sb3_value_tail(s, policy),
            ]
        for ours, theirs in pairs:
            if ours.shape != theirs.shape:
                raise ValueError(
                    f"SB3 policy parameter of shape {tuple(theirs.shape)} does not fit "
                    f"{tuple(ours.shape)}: not an MlpPolicy for obs dim {self.D}, {self.A} actions"
                )
        return pairs

    def _sb3_value_tail(self, s: int, policy: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The value net's second layer and head: (ours, SB3's) for run ``s``."""
        vf = policy.mlp_extractor.value_net
        return [
            (self.w2[self.S + s, :-1], vf[2].weight.T),
            (self.w2[self.S + s, -1], vf[2].bias),
            (self.w3[self.S + s, :-1, :1], policy.value_net.weight.T),
            (self.w3[self.S + s, -1, :1], policy.value_net.bias),
        ]

    def load_sb3(self, s: int, policy: Any, seed: int = 0) -> None:
        """Copy an SB3 ``ActorCriticPolicy``'s parameters into run ``s``.

        With a critic input of its own, the critic takes SB3's value net's second layer and head,
        and a first layer drawn as SB3 draws one (orthogonal, gain √2, zero bias) from ``seed``.
        """
        with torch.no_grad():
            for ours, theirs in self._sb3_pairs(s, policy):
                ours.copy_(theirs)
            if self.C is not None:
                for ours, theirs in self._sb3_value_tail(s, policy):
                    ours.copy_(theirs)
                assert self.w1v is not None
                weight = orthogonal(self.C, self.H, math.sqrt(2), np.random.default_rng(seed))
                self.w1v[s, :-1].copy_(torch.as_tensor(weight))
                self.w1v[s, -1].zero_()

    def store_sb3(self, s: int, policy: Any) -> None:
        """Copy run ``s``'s parameters into an SB3 ``ActorCriticPolicy`` (with a critic input of
        its own, the actor's alone: SB3's value net reads the observation, so it keeps what it
        holds)."""
        with torch.no_grad():
            for ours, theirs in self._sb3_pairs(s, policy):
                theirs.copy_(ours)

    def sb3_order(self, s: int, policy: Any, flat: torch.Tensor) -> list[torch.Tensor]:
        """Run ``s``'s slice of ``flat`` (e.g. an optimizer state laid out as ``theta``) as tensors
        in the order and orientation of ``policy.parameters()`` (zeros for SB3's value net when
        the critic has an input of its own: nothing trained it)."""
        w1, w2, w3 = self._views(flat)
        H, S = self.H, self.S
        pi, vf = policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net
        pairs = [
            (pi[0].weight, w1[s, :-1, :H].T),
            (pi[0].bias, w1[s, -1, :H]),
            (pi[2].weight, w2[s, :-1].T),
            (pi[2].bias, w2[s, -1]),
            (policy.action_net.weight, w3[s, :-1].T),
            (policy.action_net.bias, w3[s, -1]),
        ]
        if self.C is None:
            pairs += [
                (vf[0].weight, w1[s, :-1, H:].T),
                (vf[0].bias, w1[s, -1, H:]),
                (vf[2].weight, w2[S + s, :-1].T),
                (vf[2].bias, w2[S + s, -1]),
                (policy.value_net.weight, w3[S + s, :-1, :1].T),
                (policy.value_net.bias, w3[S + s, -1, :1]),
            ]
        by_param = {id(p): t for p, t in pairs}
        return [
            by_param[id(p)].contiguous() if id(p) in by_param else torch.zeros_like(p)
            for p in policy.parameters()
        ]

    def select(self, keep: list[int]) -> StackedActorCritic:
        """A new stack of the runs ``keep`` (in that order), parameters copied."""
        out = StackedActorCritic(
            len(keep), self.D, self.A, self.device, self.C, self.native_kernels
        )
        index = torch.as_tensor(keep, device=self.device)
        for dst, src in zip(out.run_blocks(out.theta), self.run_blocks(self.theta), strict=True):
            dst.copy_(src.index_select(1, index))
        return out

    # -- forward passes ------------------------------------------------------------------------

    def _scratch(self, n: int) -> dict[str, torch.Tensor]:
        """Work buffers for batches of ``n`` samples per run, and the views the passes read and
        write them through (kept: shapes repeat every step, and a view costs a torch call)."""
        bufs = self._buffers.get(n)
        if bufs is None:
            S, H, A, dev = self.S, self.H, self.A, self.device
            # ordinary tensors also when first asked for inside an update's inference mode, so
            # that a forward pass outside one may write into them
            with torch.inference_mode(False):
                h1 = torch.ones(2, S, n, H + 1, device=dev)  # last column: the constant 1 (bias)
                h2 = torch.ones(2 * S, n, H + 1, device=dev)
                pre1 = torch.empty(S, n, 2 * H, device=dev)  # both nets' first layers at once
                heads = torch.empty(2 * S, A, n, device=dev)  # the heads' product, transposed
                dout = torch.zeros(2 * S, n, A, device=dev)
                dpre1 = torch.empty(S, n, 2, H, device=dev)
                dh1 = torch.empty(2 * S, n, H, device=dev)
                bufs = {
                    "h1": h1,
                    "h1_tanh": h1[..., :H],
                    "h1_nets": h1.view(2 * S, n, H + 1),
                    "h1_nets_T": h1.view(2 * S, n, H + 1).transpose(1, 2),
                    "h2": h2,
                    "h2_tanh": h2[..., :H],
                    "h2_T": h2.transpose(1, 2),
                    "pre1": pre1,
                    # tanh writes each net's half into its own slab of h1: (S, n, 2, H) → (2, S,
                    # n, H)
                    "pre1_nets": pre1.view(S, n, 2, H).permute(2, 0, 1, 3),
                    "pre2": torch.empty(2 * S, n, H, device=dev),
                    "heads": heads,
                    "logits": heads[:S].transpose(1, 2),
                    "values": heads[S:, 0],
                    "dout": dout,
                    "dout_logits": dout[:S],
                    "dout_values": dout[S:, :, 0],
                    "dout_T": dout.transpose(1, 2),
                    "g3_T": torch.empty(2 * S, A, H + 1, device=dev),
                    "dh2": torch.empty(2 * S, n, H, device=dev),
                    "dh1": dh1,
                    "dh1_nets": dh1.view(2, S, n, H),
                    "dpre1": dpre1,
                    "dpre1_nets": dpre1.permute(2, 0, 1, 3),
                    "dpre1_flat": dpre1.view(S, n, 2 * H),
                }
            if self.fused:
                bufs["heads_array"], bufs["dout_array"] = heads.numpy(), dout.numpy()
                # the tanh loops' views: the first layers' product, both nets' halves side by
                # side, or with a critic input of its own the two products stacked
                pre1_tanh = pre1
                if self.C is not None:
                    with torch.inference_mode(False):
                        bufs["pre1_split"] = torch.empty(2, S, n, H, device=dev)
                    pre1_tanh = bufs["pre1_split"]
                bufs["tanh1"] = fused.tanh_rows_of(pre1_tanh.numpy(), h1.numpy())
                bufs["tanh2"] = fused.tanh_rows_of(bufs["pre2"].numpy(), h2.numpy())
            self._buffers[n] = bufs
        return bufs

    def output_arrays(self, n: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """numpy views (CPU stacks with :attr:`fused` only) of the buffers of passes of ``n``
        samples: the heads' product that :meth:`forward` writes, (2S, A, n) (logits in
        ``[:S]``, values in row 0 of ``[S:]``), and the gradient w.r.t. it that
        :meth:`backward_from_output_grad` reads, (2S, n, A) (logits' in ``[:S]``, values' in
        column 0 of ``[S:]``, whose other columns must stay zero)."""
        bufs = self._scratch(n)
        return bufs["heads_array"], bufs["dout_array"]

    def _critic_input(self, x: torch.Tensor, critic_x: torch.Tensor | None) -> torch.Tensor:
        if self.C is None:
            return x
        if critic_x is None:
            raise ValueError(f"this stack's critic reads an input of its own (size {self.C})")
        return critic_x

    def forward(
        self, x: torch.Tensor, critic_x: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits and values of every run for its own batch.

        Args:
            x: (S, n, D + 1) float observations with a last column of ones.
            critic_x: (S, n, C + 1) the critic's inputs with a last column of ones (only, and
                needed, with a ``critic_dim``).

        Returns:
            logits (S, n, A) and values (S, n), views of work buffers that the next forward pass
            of the same ``n`` overwrites.
        """
        bufs = self._scratch(x.shape[1])
        if self.fused:
            return self._forward_fused(bufs, x, critic_x)
        h1_tanh = bufs["h1_tanh"]
        # the products doubled in the GEMM (alpha = 2: exact, the bits of a product times 2),
        # tanh as 2σ(2x) − 1 (tanh_into)
        if self.C is None:
            pre1 = bufs["pre1"]
            torch.baddbmm(pre1, x, self.w1, beta=0, alpha=2, out=pre1)
            tanh_of_doubled(bufs["pre1_nets"], out=h1_tanh)
        else:
            assert self.w1v is not None
            tanh_into(torch.bmm(x, self.w1), out=h1_tanh[0])
            tanh_into(torch.bmm(self._critic_input(x, critic_x), self.w1v), out=h1_tanh[1])
        pre2 = bufs["pre2"]
        torch.baddbmm(pre2, bufs["h1_nets"], self.w2, beta=0, alpha=2, out=pre2)
        tanh_of_doubled(pre2, out=bufs["h2_tanh"])
        # the heads' product transposed, (2S, A, n): with A columns MKL is several times slower
        # than with A rows (bench: 95 → 34 µs at 8 runs × 64)
        torch.bmm(self._w3_T, bufs["h2_T"], out=bufs["heads"])
        return bufs["logits"], bufs["values"]

    def _forward_fused(
        self, bufs: dict[str, Any], x: torch.Tensor, critic_x: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` with :mod:`crop_marl.rl.fused`'s tanh (:attr:`fused` stacks)."""
        if self.C is None:
            torch.bmm(x, self.w1, out=bufs["pre1"])
        else:
            split = bufs["pre1_split"]
            torch.bmm(x, self.w1, out=split[0])
            torch.bmm(self._critic_input(x, critic_x), self.w1v, out=split[1])
        fused.tanh_rows(*bufs["tanh1"])
        torch.bmm(bufs["h1_nets"], self.w2, out=bufs["pre2"])
        fused.tanh_rows(*bufs["tanh2"])
        torch.bmm(self._w3_T, bufs["h2_T"], out=bufs["heads"])
        return bufs["logits"], bufs["values"]

    def backward(
        self,
        x: torch.Tensor,
        dlogits: torch.Tensor,
        dvalues: torch.Tensor,
        critic_x: torch.Tensor | None = None,
    ) -> None:
        """Gradients into ``grad`` of a loss given its gradients w.r.t. the last :meth:`forward`'s
        outputs (which must have been for this ``x`` and ``critic_x``).

        Args:
            x: (S, n, D + 1) the forward pass's input.
            dlogits: (S, n, A).
            dvalues: (S, n).
            critic_x: (S, n, C + 1) the forward pass's critic input (with a ``critic_dim``).
        """
        bufs = self._scratch(x.shape[1])
        bufs["dout_logits"].copy_(dlogits)
        bufs["dout_values"].copy_(dvalues)
        self.backward_from_output_grad(x, critic_x)

    def backward_from_output_grad(
        self, x: torch.Tensor, critic_x: torch.Tensor | None = None
    ) -> None:
        """:meth:`backward` with the gradients w.r.t. the outputs already in the buffer of
        :meth:`output_arrays` (written there by :mod:`crop_marl.rl.fused`)."""
        bufs = self._scratch(x.shape[1])
        # g3 through its transpose, as in forward
        self.g3.copy_(torch.bmm(bufs["dout_T"], bufs["h2"], out=bufs["g3_T"]).transpose(1, 2))
        dh = torch.bmm(bufs["dout"], self._w3_tanh_T, out=bufs["dh2"])
        self._through_tanh(dh, bufs["h2_tanh"], out=dh)
        torch.bmm(bufs["h1_nets_T"], dh, out=self.g2)
        torch.bmm(dh, self._w2_tanh_T, out=bufs["dh1"])
        dh, t1 = bufs["dh1_nets"], bufs["h1_tanh"]
        if self.C is None:
            self._through_tanh(dh, t1, out=bufs["dpre1_nets"])
            torch.bmm(x.transpose(1, 2), bufs["dpre1_flat"], out=self.g1)
            return
        assert self.g1v is not None
        dpre = self._through_tanh(dh, t1)  # (2, S, n, H)
        torch.bmm(x.transpose(1, 2), dpre[0], out=self.g1)
        torch.bmm(self._critic_input(x, critic_x).transpose(1, 2), dpre[1], out=self.g1v)

    def _through_tanh(
        self, grad: torch.Tensor, t: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``grad · (1 − t²)``: a gradient w.r.t. tanh's output ``t`` taken back to its input."""
        if self.native_kernels:
            if out is None:
                return torch.ops.aten.tanh_backward(grad, t)
            return torch.ops.aten.tanh_backward.grad_input(grad, t, grad_input=out)
        return torch.addcmul(grad, grad * t, t, value=-1, out=out)

    def log_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        """(S, n, A) log-probabilities of :meth:`forward`'s logits (a view of the heads'
        (S, A, n) product: with native kernels the softmax runs along that layout's dim 1)."""
        if self.native_kernels:
            return torch.log_softmax(logits.transpose(1, 2), 1).transpose(1, 2)
        # log-softmax through logsumexp: the same values, faster over 4 actions
        return logits - torch.logsumexp(logits, -1, keepdim=True)

    def values_of(self, runs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Values of single inputs, each under its own run's value net.

        Args:
            runs: (k,) int64 run indices.
            x: (k, D + 1) float observations with a last column of ones ((k, C + 1) critic
                inputs with a ``critic_dim``).

        Returns:
            (k,) values.
        """
        H = self.H
        if self.C is None:
            w1 = self.w1.index_select(0, runs)[:, :, H:]
        else:
            assert self.w1v is not None
            w1 = self.w1v.index_select(0, runs)
        w2 = self.w2.index_select(0, runs + self.S)
        w3 = self.w3.index_select(0, runs + self.S)[:, :, :1]
        h = torch.bmm(x[:, None, :], w1).tanh_()
        h = torch.bmm(torch.cat([h, torch.ones_like(h[..., :1])], 2), w2).tanh_()
        return torch.bmm(torch.cat([h, torch.ones_like(h[..., :1])], 2), w3).view(-1)

    def clip_grad_norm(self, max_norm: torch.Tensor) -> torch.Tensor:
        """Scale each run's gradient to norm at most ``max_norm`` (S,), as
        ``torch.nn.utils.clip_grad_norm_`` does per model; returns the norms before (S,)."""
        if self.fused:
            fused.clip_grad_norms(self.grad_array, self.block_table, max_norm.numpy(), self._norms)
            return torch.from_numpy(self._norms.copy())
        squares = None
        for block in self._grad_blocks:
            part = (block * block).sum((0, 2))
            squares = part if squares is None else squares + part
        norms = squares.sqrt()
        c = _constants(self.device)
        coef = (max_norm / (norms + c.clip_eps)).clamp_(max=c.one).view(1, -1, 1)
        for block in self._grad_blocks:
            block.mul_(coef)
        return norms


def orthogonal(rows: int, cols: int, gain: float, rng: np.random.Generator) -> NDArray[np.float32]:
    """A (rows, cols) matrix with orthonormal columns or rows, times ``gain``: what
    ``torch.nn.init.orthogonal_`` draws for a layer's (cols, rows) weight, here from ``rng``."""
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q *= np.sign(np.diag(r))
    q = q if rows >= cols else q.T
    return (gain * q).astype(np.float32)


def tanh_into(x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """tanh(x) into ``out`` as 2·σ(2x) − 1, ``x`` a temporary (scaled in place): torch's CPU
    tanh costs about twice its sigmoid at these sizes; the two agree to a few float32 ulps of 1
    (|Δ| ≤ 2.4e-7)."""
    return tanh_of_doubled(x.mul_(_constants(x.device).two), out)


def tanh_of_doubled(x2: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """tanh(x) into ``out`` from ``x2`` = 2x: 2·σ(x2) − 1 (see :func:`tanh_into`)."""
    torch.sigmoid(x2, out=out)
    # −1 + 2·σ in one pass: the product by 2 is exact, so one rounding either way (the bits of
    # out.mul_(2).sub_(1))
    return torch.add(_constants(out.device).minus_one, out, alpha=2, out=out)


def with_ones(x: torch.Tensor) -> torch.Tensor:
    """``x`` (..., D) with a last column of ones appended (the bias input)."""
    return torch.cat([x, torch.ones_like(x[..., :1])], -1)


# -- optimizers over the flat parameters ---------------------------------------------------------


class PerRun:
    """A per-run value (S,) spread over every element of a tensor laid out as ``theta``; cached
    until the values change (learning rates change only with a schedule)."""

    def __init__(self, model: StackedActorCritic):
        self.model = model
        self._key: tuple[float, ...] | None = None
        self._elements = torch.empty_like(model.theta)

    def __call__(self, values: NDArray[np.float64]) -> torch.Tensor:
        key = tuple(float(v) for v in values)
        if key != self._key:
            per_run = torch.as_tensor(values, dtype=torch.float32, device=self.model.device)
            for block in self.model.run_blocks(self._elements):
                block.copy_(per_run.view(1, -1, 1).expand_as(block))
            self._key = key
        return self._elements


class StackedAdam:
    """``torch.optim.Adam`` (no weight decay, not amsgrad) on every run's parameters at once, with
    a learning rate per run. All runs step together (one step count)."""

    def __init__(self, model: StackedActorCritic, eps: float, betas: tuple[float, float]):
        self.model, self.eps, self.betas = model, float(eps), betas
        self.exp_avg = torch.zeros_like(model.theta)
        self.exp_avg_sq = torch.zeros_like(model.theta)
        self.step_count = 0
        self._step = torch.zeros((), dtype=torch.float32, device=model.device)
        self._per_run = PerRun(model)

    def step(self, lr: NDArray[np.float64]) -> None:
        """One Adam step with learning rates ``lr`` (S,)."""
        model = self.model
        self.step_count += 1
        self._step.add_(_constants(model.device).one)
        beta1, beta2 = self.betas
        if np.all(lr == lr[0]):
            # torch's fused kernel (what fast_torch gives SB3): one call for all runs' parameters
            torch._fused_adam_(
                [model.theta],
                [model.grad],
                [self.exp_avg],
                [self.exp_avg_sq],
                [],
                [self._step],
                lr=float(lr[0]),
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=self.eps,
                amsgrad=False,
                maximize=False,
            )
            return
        # learning rates that differ between runs: torch's single-tensor Adam, step size per run
        self.exp_avg.lerp_(model.grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(model.grad, model.grad, value=1 - beta2)
        bias1 = 1 - beta1**self.step_count
        bias2_sqrt = (1 - beta2**self.step_count) ** 0.5
        denom = (self.exp_avg_sq.sqrt() / bias2_sqrt).add_(self.eps)
        model.theta.sub_(self.exp_avg / denom * self._per_run(np.asarray(lr) / bias1))

    def select(self, model: StackedActorCritic, keep: list[int]) -> StackedAdam:
        """The state of the runs ``keep`` for ``model`` (their stack, from :meth:`select`)."""
        out = StackedAdam(model, self.eps, self.betas)
        out.step_count = self.step_count
        out._step.fill_(self.step_count)
        _select_state(self.model, model, keep, [(self.exp_avg, out.exp_avg)])
        _select_state(self.model, model, keep, [(self.exp_avg_sq, out.exp_avg_sq)])
        return out

    def sb3_state(self, s: int, policy: Any, lr: float) -> dict[str, Any]:
        """Run ``s``'s state as ``state_dict()`` of a torch Adam over ``policy.parameters()``."""
        avg = self.model.sb3_order(s, policy, self.exp_avg)
        avg_sq = self.model.sb3_order(s, policy, self.exp_avg_sq)
        state = {
            i: {"step": torch.tensor(float(self.step_count)), "exp_avg": a, "exp_avg_sq": b}
            for i, (a, b) in enumerate(zip(avg, avg_sq, strict=True))
        }
        return _with_state(policy.optimizer.state_dict(), state, lr)


class StackedRMSprop:
    """``torch.optim.RMSprop`` (no momentum, not centered, no weight decay) per run, as SB3's A2C
    configures it (``alpha``, ``eps``), with a learning rate per run."""

    def __init__(self, model: StackedActorCritic, alpha: float, eps: float):
        self.model, self.alpha, self.eps = model, float(alpha), float(eps)
        self.square_avg = torch.zeros_like(model.theta)
        self.step_count = 0
        self._per_run = PerRun(model)

    def step(self, lr: NDArray[np.float64]) -> None:
        """One RMSprop step with learning rates ``lr`` (S,)."""
        model = self.model
        self.step_count += 1
        grad = model.grad
        if model.fused:
            fused.rmsprop_step(
                model.theta_array, model.grad_array, self.square_avg.numpy(), model.block_table,
                np.asarray(lr, dtype=np.float32), np.float32(self.alpha), np.float32(self.eps),
            )  # fmt: skip
            return
        self.square_avg.mul_(self.alpha).addcmul_(grad, grad, value=1 - self.alpha)
        avg = self.square_avg.sqrt().add_(self.eps)
        if np.all(lr == lr[0]):
            model.theta.addcdiv_(grad, avg, value=-float(lr[0]))
        else:
            model.theta.sub_(grad / avg * self._per_run(lr))

    def select(self, model: StackedActorCritic, keep: list[int]) -> StackedRMSprop:
        """The state of the runs ``keep`` for ``model`` (their stack, from :meth:`select`)."""
        out = StackedRMSprop(model, self.alpha, self.eps)
        out.step_count = self.step_count
        _select_state(self.model, model, keep, [(self.square_avg, out.square_avg)])
        return out

    def sb3_state(self, s: int, policy: Any, lr: float) -> dict[str, Any]:
        """Run ``s``'s state as ``state_dict()`` of a torch RMSprop over ``policy.parameters()``."""
        avg = self.model.sb3_order(s, policy, self.square_avg)
        state = {
            i: {"step": torch.tensor(float(self.step_count)), "square_avg": a}
            for i, a in enumerate(avg)
        }
        return _with_state(policy.optimizer.state_dict(), state, lr)


def _select_state(
    old: StackedActorCritic,
    new: StackedActorCritic,
    keep: list[int],
    pairs: list[tuple[torch.Tensor, torch.Tensor]],
) -> None:
    index = torch.as_tensor(keep, device=old.device)
    for src_flat, dst_flat in pairs:
        for dst, src in zip(new.run_blocks(dst_flat), old.run_blocks(src_flat), strict=True):
            dst.copy_(src.index_select(1, index))


def _with_state(template: dict[str, Any], state: dict[int, Any], lr: float) -> dict[str, Any]:
    groups = [{**g, "lr": lr} for g in template["param_groups"]]
    return {"state": state, "param_groups": groups}


# -- the algorithms ------------------------------------------------------------------------------


@dataclass
class Rollout:
    """One rollout of every run, in SB3's ``RolloutBuffer`` order after ``swap_and_flatten``:
    sample ``i = slot · n_steps + t``.

    Attributes:
        obs: (S, N, D + 1) float observations with a column of ones.
        actions: (S, N) int64.
        log_probs: (S, N) the behaviour policy's log-probabilities of ``actions``.
        values: (S, N) its values.
        advantages: (S, N) GAE advantages.
        returns: (S, N) ``advantages + values``.
        critic_obs: (S, N, C + 1) the critic's inputs with a column of ones, for a stack with a
            ``critic_dim`` (None: the critic reads ``obs``).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    critic_obs: torch.Tensor | None = None


def gae(
    rewards: NDArray[np.float32],
    values: NDArray[np.float32],
    episode_starts: NDArray[np.float32],
    last_values: NDArray[np.float32],
    dones: NDArray[np.float32],
    gamma: NDArray[np.float32],
    gae_lambda: NDArray[np.float32],
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """SB3's ``RolloutBuffer.compute_returns_and_advantage`` for every run at once.

    Args:
        rewards, values, episode_starts: (n_steps, S, slots) float32, as SB3's buffer holds them
            (rewards with the timeout bootstrap already added).
        last_values: (S, slots) values of the observation after the last step.
        dones: (S, slots) whether the last step ended its episode.
        gamma, gae_lambda: (S, 1) per run.

    Returns:
        advantages and returns, (n_steps, S, slots) float32.
    """
    n_steps = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last = np.zeros_like(last_values)
    # as SB3 computes it: the product in double precision, then one rounding to float32
    decay = (np.asarray(gamma, np.float64) * np.asarray(gae_lambda, np.float64)).astype(np.float32)
    gamma = np.asarray(gamma).astype(np.float32)
    for step in reversed(range(n_steps)):
        if step == n_steps - 1:
            next_non_terminal = 1.0 - dones.astype(np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last = delta + decay * next_non_terminal * last
        advantages[step] = last
    return advantages, advantages + values


def flatten_steps(arr: torch.Tensor) -> torch.Tensor:
    """(n_steps, S, slots, ...) → (S, slots · n_steps, ...), SB3's ``swap_and_flatten`` per run."""
    n_steps, S, slots = arr.shape[:3]
    return arr.permute(1, 2, 0, *range(3, arr.dim())).reshape(S, slots * n_steps, *arr.shape[3:])


@dataclass
class PPOSettings:
    """PPO's per-update settings, one value per run where runs may differ ((S,) arrays).

    Attributes:
        lr: learning rates this update (SB3 evaluates its schedule before each update).
        clip_range: the surrogate's clip range.
        ent_coef, vf_coef: loss weights.
        max_grad_norm: per-run gradient norm bound.
        n_epochs, batch_size: shared by all runs (they fix the data's shape).
        normalize_advantage: per-minibatch advantage normalisation (shared).
    """

    lr: NDArray[np.float64]
    clip_range: NDArray[np.float64]
    ent_coef: NDArray[np.float64]
    vf_coef: NDArray[np.float64]
    max_grad_norm: NDArray[np.float64]
    n_epochs: int
    batch_size: int
    normalize_advantage: bool = True


def _column(values: NDArray[np.float64], device: torch.device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.float32), device=device).view(-1, 1, 1)


def _minibatches(n: int, batch_size: int) -> list[slice]:
    return [slice(start, min(start + batch_size, n)) for start in range(0, n, batch_size)]


def _normalized(adv: torch.Tensor, batches: list[slice]) -> torch.Tensor:
    """Each minibatch's advantages normalised by its own mean and (unbiased) std, as SB3 does
    (a minibatch of one sample is left as is)."""
    S, n = adv.shape
    out = torch.empty_like(adv)
    full = [b for b in batches if b.stop - b.start == batches[0].stop - batches[0].start]
    size = batches[0].stop - batches[0].start
    whole = len(full) * size
    if size > 1:
        chunk = adv[:, :whole].view(S, len(full), size)
        mean, std = chunk.mean(-1, keepdim=True), chunk.std(-1, keepdim=True)
        out[:, :whole] = ((chunk - mean) / (std + 1e-8)).view(S, whole)
    else:
        out[:, :whole] = adv[:, :whole]
    if whole < n:
        rest = adv[:, whole:]
        if n - whole > 1:
            rest = (rest - rest.mean(-1, keepdim=True)) / (rest.std(-1, keepdim=True) + 1e-8)
        out[:, whole:] = rest
    return out


@dataclass
class UpdateStats:
    """What SB3 logs after an update, per run (S,) arrays."""

    values: dict[str, NDArray[np.float64]]


# The updates run in inference mode: gradients are computed by hand, and without autograd's
# dispatch each of the many small torch calls of a minibatch step costs less (bench: -15%).
@torch.inference_mode()
def ppo_update(
    model: StackedActorCritic,
    optimizer: StackedAdam,
    data: Rollout,
    settings: PPOSettings,
    permutations: NDArray[np.int64],
) -> UpdateStats:
    """SB3's ``PPO.train()`` for every run: ``n_epochs`` passes over its rollout in minibatches of
    ``batch_size`` drawn through its own permutation, clipped surrogate (no value clipping),
    per-minibatch advantage normalisation, ``vf_coef``·MSE value loss, ``ent_coef``·entropy,
    per-run gradient-norm clipping, one optimizer step per minibatch.

    Args:
        permutations: (n_epochs, S, N) the sample order of each epoch of each run (SB3 draws
            ``np.random.permutation(N)`` at each epoch's start).

    Returns:
        the figures SB3 logs, per run (means over minibatches; approx_kl over the last epoch).
    """
    S, N = data.actions.shape
    device = model.device
    batches = _minibatches(N, settings.batch_size)
    clip = np.asarray(settings.clip_range, dtype=np.float64)
    lo, hi = _column(1 - clip, device), _column(1 + clip, device)
    vf2 = _column(2 * np.asarray(settings.vf_coef, dtype=np.float64), device).view(-1, 1)
    ent = _column(settings.ent_coef, device)
    with_entropy = bool(np.any(np.asarray(settings.ent_coef) != 0))
    max_norm = torch.as_tensor(settings.max_grad_norm, dtype=torch.float32, device=device)
    offsets = torch.arange(S, device=device)[:, None] * N
    zero = torch.zeros((), device=device)
    # what SB3 logs, per sample of each minibatch (written in place, reduced once at the end):
    # min(surrogates), squared value error, −entropy, clipped or not, approx KL
    size = batches[0].stop - batches[0].start
    shape = (settings.n_epochs, len(batches), S, size)
    logs = torch.zeros((5, *shape), device=device)
    A = model.A
    one = _constants(device).one
    # per minibatch size (the last may be shorter): the value loss's and the policy loss's
    # gradient factors, and the entropy's
    factors = {
        n: (vf2 / n, _constant(-1.0 / n, device), ent / n)
        for n in {b.stop - b.start for b in batches}
    }
    fused_epochs = _FusedEpochs(model, optimizer, settings, data) if model.fused else None
    for epoch in range(settings.n_epochs):
        perm = torch.as_tensor(permutations[epoch], device=device)
        rows = perm + offsets  # (S, N) each sample's row in data.obs viewed (S·N, D + 1)
        actions = torch.gather(data.actions, 1, perm)
        old_log_prob = torch.gather(data.log_probs, 1, perm)
        returns = torch.gather(data.returns, 1, perm)
        adv = torch.gather(data.advantages, 1, perm)
        if settings.normalize_advantage:
            adv = _normalized(adv, batches)
        if fused_epochs is not None:
            fused_epochs.epoch(rows, (actions, old_log_prob, returns, adv), logs[:, epoch])
            continue
        obs = data.obs.view(S * N, -1).index_select(0, rows.view(-1)).view(S, N, -1)
        critic_obs = None
        if data.critic_obs is not None:
            critic_obs = data.critic_obs.view(S * N, -1).index_select(0, rows.view(-1))
            critic_obs = critic_obs.view(S, N, -1)
        actions, old_log_prob = actions[..., None], old_log_prob[..., None]
        onehot = torch.zeros(S, N, A, device=device).scatter_(2, actions, 1.0)
        adv = adv[..., None]
        # every minibatch's views at once (split's chunks are _minibatches' slices)
        chunks = [t.split(size, 1) for t in (obs, actions, onehot, old_log_prob, returns, adv)]
        critic_chunks = [None] * len(batches) if critic_obs is None else critic_obs.split(size, 1)
        epoch_logs = [log[epoch] for log in logs]
        for k, (x, act, hot, old, ret, a) in enumerate(zip(*chunks, strict=True)):
            n = x.shape[1]
            vf_factor, pg_factor, ent_factor = factors[n]
            xc = critic_chunks[k]
            logits, values = model.forward(x, xc)
            log_softmax = model.log_softmax(logits)
            probs = log_softmax.exp()
            log_ratio = torch.gather(log_softmax, 2, act) - old
            ratio = log_ratio.exp()
            clipped = torch.clamp(ratio, lo, hi)
            surrogate, surrogate_clipped = ratio * a, clipped * a
            # the loss is −mean(min(surrogate, surrogate_clipped)); where the unclipped one is the
            # minimum the gradient flows through the ratio (torch.min splits a tie in halves,
            # which add up to the same), elsewhere the clipped term is constant
            grad_log_prob = torch.where(surrogate <= surrogate_clipped, surrogate, zero)
            grad_log_prob.mul_(pg_factor)
            dlogits = (hot - probs).mul_(grad_log_prob)
            value_error = values - ret
            dvalues = value_error * vf_factor
            neg_entropy = (probs * log_softmax).sum(-1, keepdim=True)
            if with_entropy:
                # d(−mean entropy)/dlogits = p·(log p + H)/n with H = −Σ p log p
                dlogits += probs * (log_softmax - neg_entropy) * ent_factor
            model.backward(x, dlogits, dvalues, xc)
            model.clip_grad_norm(max_norm)
            optimizer.step(settings.lr)
            if n == size:
                out = [log[k] for log in epoch_logs]
                torch.minimum(surrogate, surrogate_clipped, out=out[0].view(S, n, 1))
                torch.mul(value_error, value_error, out=out[1])
                out[2].copy_(neg_entropy.view(S, n))
                out[3].view(S, n, 1).copy_(ratio != clipped)
                torch.sub(ratio - one, log_ratio, out=out[4].view(S, n, 1))
            else:  # a last, shorter minibatch: its means, spread over a row
                parts = (
                    torch.minimum(surrogate, surrogate_clipped),
                    value_error * value_error,
                    neg_entropy,
                    (ratio != clipped).float(),
                    (ratio - one) - log_ratio,
                )
                for log, part in zip(epoch_logs, parts, strict=True):
                    log[k] = part.reshape(S, n).mean(1, keepdim=True)
    # (figure, epoch, minibatch, run)
    host = logs.mean(-1).cpu().numpy().astype(np.float64)
    last = host[:, -1, -1]  # SB3 logs the last minibatch's total loss
    loss = (
        -last[0] + np.asarray(settings.ent_coef) * last[2] + np.asarray(settings.vf_coef) * last[1]
    )
    stats = {
        "train/loss": loss,
        "train/entropy_loss": host[2].mean((0, 1)),
        "train/policy_gradient_loss": -host[0].mean((0, 1)),
        "train/value_loss": host[1].mean((0, 1)),
        "train/approx_kl": host[4, -1].mean(0),
        "train/clip_fraction": host[3].mean((0, 1)),
        "train/clip_range": clip,
    }
    return UpdateStats(stats)


class _FusedEpochs:
    """The epochs of :func:`ppo_update` with each minibatch's elementwise work in one
    :func:`~crop_marl.rl.fused.ppo_minibatch_grads` call (CPU stacks with ``fused``): the
    settings as the loops take them and the minibatch buffers, made once per update.

    Each minibatch's observations are gathered as it comes, into a buffer kept for the update (a
    gathered epoch of a 121-cell observation is 32 MB at 8 runs: written and read back from
    memory, where a minibatch's stays in the cache for its product).
    """

    def __init__(
        self,
        model: StackedActorCritic,
        optimizer: StackedAdam,
        settings: PPOSettings,
        data: Rollout,
    ):
        self.model, self.optimizer, self.settings = model, optimizer, settings
        clip = np.asarray(settings.clip_range, dtype=np.float64)
        self.low, self.high = (1 - clip).astype(np.float32), (1 + clip).astype(np.float32)
        self.vf2 = (2 * np.asarray(settings.vf_coef, dtype=np.float64)).astype(np.float32)
        self.ent = np.asarray(settings.ent_coef, dtype=np.float32)
        self.with_entropy = bool(np.any(self.ent != 0))
        self.max_norm = torch.as_tensor(settings.max_grad_norm, dtype=torch.float32)
        self.sources = [
            t.view(-1, t.shape[-1]) for t in (data.obs, data.critic_obs) if t is not None
        ]
        self.buffers: dict[int, list[torch.Tensor]] = {}

    def _inputs(self, index: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The (S, n, D + 1) observations (and critic inputs) of the rows ``index`` (S·n,)."""
        buffers = self.buffers.get(n)
        if buffers is None:
            buffers = [torch.empty(self.model.S, n, t.shape[-1]) for t in self.sources]
            self.buffers[n] = buffers
        for source, buffer in zip(self.sources, buffers, strict=True):
            torch.index_select(source, 0, index, out=buffer.view(-1, source.shape[-1]))
        return buffers[0], (buffers[1] if len(buffers) > 1 else None)

    def epoch(
        self, rows: torch.Tensor, samples: tuple[torch.Tensor, ...], logs: torch.Tensor
    ) -> None:
        """One epoch.

        Args:
            rows: (S, N) the epoch's order: the rows of ``data.obs`` viewed (S·N, D + 1).
            samples: (S, N) each, in that order: actions, old log-probabilities, returns,
                advantages (normalised per minibatch where the settings say).
            logs: (5, minibatches, S, batch size) written: the figures
                :func:`~crop_marl.rl.fused.ppo_minibatch_grads` logs per sample (a last,
                shorter minibatch's row holds their means).
        """
        model, size = self.model, self.settings.batch_size
        arrays = [t.numpy() for t in samples]
        log_array = logs.numpy()
        for k, chunk in enumerate(rows.split(size, 1)):
            n = chunk.shape[1]
            x, xc = self._inputs(chunk.reshape(-1), n)
            model.forward(x, xc)
            heads, dout = model.output_arrays(n)
            out = log_array[:, k] if n == size else np.empty((5, model.S, n), dtype=np.float32)
            fused.ppo_minibatch_grads(
                heads, *arrays, k * size, self.low, self.high, self.vf2 / n, np.float32(-1.0 / n),
                self.ent / n, self.with_entropy, dout, out,
            )  # fmt: skip
            model.backward_from_output_grad(x, xc)
            model.clip_grad_norm(self.max_norm)
            self.optimizer.step(self.settings.lr)
            if n != size:  # a last, shorter minibatch: its means, spread over a row
                log_array[:, k] = out.mean(-1, keepdims=True)


@dataclass
class A2CSettings:
    """A2C's per-update settings ((S,) arrays where runs may differ)."""

    lr: NDArray[np.float64]
    ent_coef: NDArray[np.float64]
    vf_coef: NDArray[np.float64]
    max_grad_norm: NDArray[np.float64]
    normalize_advantage: bool = False


@torch.inference_mode()
def a2c_update(
    model: StackedActorCritic,
    optimizer: StackedRMSprop | StackedAdam,
    data: Rollout,
    settings: A2CSettings,
) -> UpdateStats:
    """SB3's ``A2C.train()`` for every run: one gradient step on the whole rollout, policy loss
    ``−mean(A·log π)``, ``vf_coef``·MSE value loss, ``ent_coef``·entropy, per-run gradient-norm
    clipping (the mean over the rollout does not depend on its order, so no shuffle is drawn)."""
    S, N = data.actions.shape
    device = model.device
    vf = _column(settings.vf_coef, device)
    ent = _column(settings.ent_coef, device)
    adv = data.advantages
    if settings.normalize_advantage:
        adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
    max_norm = torch.as_tensor(settings.max_grad_norm, dtype=torch.float32, device=device)
    if model.fused:
        return _a2c_update_fused(model, optimizer, data, settings, adv, max_norm)
    logits, values = model.forward(data.obs, data.critic_obs)
    log_softmax = model.log_softmax(logits) if model.native_kernels else logits.log_softmax(-1)
    probs = log_softmax.exp()
    log_prob = torch.gather(log_softmax, 2, data.actions[..., None])
    onehot = torch.zeros_like(probs).scatter_(2, data.actions[..., None], 1.0)
    dlogits = (onehot - probs).mul_(adv[..., None] * (-1.0 / N))
    value_error = values - data.returns
    dvalues = value_error * (vf.view(-1, 1) * (2.0 / N))
    neg_entropy = (probs * log_softmax).sum(-1, keepdim=True)
    if np.any(settings.ent_coef != 0):
        dlogits += probs * (log_softmax - neg_entropy) * (ent / N)
    policy_loss = -(adv[..., None] * log_prob).mean((1, 2))
    model.backward(data.obs, dlogits, dvalues, data.critic_obs)
    model.clip_grad_norm(max_norm)
    optimizer.step(settings.lr)
    stats = {
        "train/policy_loss": policy_loss,
        "train/value_loss": (value_error * value_error).mean(1),
        "train/entropy_loss": neg_entropy.mean((1, 2)),
    }
    return UpdateStats({k: v.cpu().numpy().astype(np.float64) for k, v in stats.items()})


def _a2c_update_fused(
    model: StackedActorCritic,
    optimizer: StackedRMSprop | StackedAdam,
    data: Rollout,
    settings: A2CSettings,
    advantages: torch.Tensor,
    max_norm: torch.Tensor,
) -> UpdateStats:
    """:func:`a2c_update`'s step with the elementwise work in one
    :func:`~crop_marl.rl.fused.a2c_grads` call (CPU stacks with ``fused``)."""
    S, N = data.actions.shape
    model.forward(data.obs, data.critic_obs)
    heads, dout = model.output_arrays(N)
    vf = np.asarray(settings.vf_coef, dtype=np.float32)
    ent = np.asarray(settings.ent_coef, dtype=np.float32)
    logs = np.empty((3, S), dtype=np.float32)
    fused.a2c_grads(
        heads, data.actions.numpy(), data.returns.numpy(), advantages.numpy(),
        vf * np.float32(2.0 / N), ent / N, bool(np.any(ent != 0)), dout, logs,
    )  # fmt: skip
    model.backward_from_output_grad(data.obs, data.critic_obs)
    model.clip_grad_norm(max_norm)
    optimizer.step(settings.lr)
    names = ("train/policy_loss", "train/value_loss", "train/entropy_loss")
    return UpdateStats(
        {name: row.astype(np.float64) for name, row in zip(names, logs, strict=True)}
    )


__all__ = [
    "HIDDEN",
    "A2CSettings",
    "PPOSettings",
    "Rollout",
    "StackedActorCritic",
    "StackedAdam",
    "StackedRMSprop",
    "a2c_update",
    "flatten_steps",
    "gae",
    "orthogonal",
    "ppo_update",
    "with_ones",
]
