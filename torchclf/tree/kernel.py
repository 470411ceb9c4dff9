"""The batched belief-tree rollout kernel (paper, Sec. III).

Starting from root beliefs [B], each depth d of the tree is one tensor of
``nodes_d`` beliefs per root. One depth step is

    for every node and each of its C controls:  UKF predict
    for each of the L representative measurements:  UKF update

so depth d + 1 holds ``nodes_d * C * L`` nodes, ordered (node, control,
branch): the children of node i under control c are ``(i*C + c)*L + j``.

Three ways to give the controls:

* per-node tree controls ``[B, T, m]`` with ``T = sum_{d<N} L**d``: depth d
  reads its ``L**d`` controls from a contiguous slice (C = 1);
* a shared sequence ``[B, N, m]``: every node at depth d applies ``u[:, d]``;
* an enumerated ``input_set`` ``[M, m]`` tried at every node (C = M), so depth
  d holds ``(M*L)**d`` nodes: the discrete-input tree search.

A ``GaussianMixture`` root (K components per node) runs the same loop on the
bank of UKFs (``GaussianSumUKF.bank``): every component is predicted, every
branch measurement updates and reweights every component, and the expected
costs are the weighted sums over components. The rules then give per-node
branch weights (``Hypotheses()``: one branch per component), so the path
weights are per root [B, nodes_d].

The value is computed backwards, V_N = E g_N and
``V_d(node) = min_c [E g_d(node, c) + aggregate_j V_{d+1}(child_{c,j})]``;
with the mean aggregation and C = 1 this equals the sum of all stage and
terminal costs weighted by their path probabilities. The cost is
differentiable in the controls, so one backward pass gives every gradient.
"""

from __future__ import annotations

import logging
import numbers
import os
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch
import torch._dynamo
from torch import Tensor

from typing import Callable

from .._validate import available_memory
from ..beliefs.chance import PREDICTIONS
from ..beliefs.gaussian import Gaussian
from ..filters.gaussian_sum import GaussianSumUKF
from .rules import Aggregation, MeasurementRule, aggregate, check_aggregation
from ..beliefs.mixture import GaussianMixture
from ..filters.ukf import UKF

log = logging.getLogger(__name__)


def branches_per_depth(horizon: int, branches) -> list[int]:
    """L at each depth 0..N-1: ``branches`` is one L for every depth or a sequence of N (``FirstDepths``)."""
    if isinstance(branches, numbers.Integral):
        return [int(branches)] * horizon
    branches = [int(b) for b in branches]
    if len(branches) != horizon:
        raise ValueError(f"branches: expected one L per depth ({horizon}), got {branches}")
    return branches


def spelled_branches(branches) -> int | list[int]:
    """L per depth as a record spells it: one number where every depth has the same."""
    per_depth = [int(branches)] if isinstance(branches, numbers.Integral) else [int(b) for b in branches]
    return per_depth[0] if len(set(per_depth)) <= 1 else per_depth


def _nodes_per_depth(horizon: int, branches, controls_per_node: int = 1) -> list[int]:
    """Nodes per root at depths 0..N: the products of C*L over the depths above."""
    nodes = [1]
    for L in branches_per_depth(horizon, branches):
        nodes.append(nodes[-1] * controls_per_node * L)
    return nodes


def tree_control_count(horizon: int, branches) -> int:
    """T = sum_{d<N} L**d (L_0 ... L_{d-1} where L varies by depth), the number of per-node controls of one root."""
    return sum(_nodes_per_depth(horizon, branches)[:-1])


def tree_nodes(horizon: int, branches, controls_per_node: int = 1) -> list[int]:
    """Nodes per root at depths 0..N: ``(C*L)**d`` (the products over the depths where L varies)."""
    return _nodes_per_depth(horizon, branches, controls_per_node)


@dataclass(frozen=True, eq=False)
class BeliefTree:
    """A rolled-out belief tree; B roots, depths 0..N, C controls per node."""

    beliefs: list[Gaussian | GaussianMixture]
    """Depth d: beliefs with batch [B, nodes_d] (depth 0 is the root); mixtures for a mixture root."""
    path_weights: list[Tensor]
    """Depth d: [nodes_d] (or [B, nodes_d] where the branch weights vary per node), product of the
    branch weights along each path. Sums to 1 per depth for C = 1 (to C**d with an input set)."""
    branch_weights: list[Tensor]
    """Depth d < N: [L] weights of the representative measurements at that step (or [B, nodes_d, C, L])."""
    stage_costs: list[Tensor]
    """Depth d < N: [B, nodes_d, C] expected stage cost of each node under each of its controls."""
    terminal_costs: Tensor
    """[B, nodes_N] expected terminal cost of each leaf."""
    node_values: list[Tensor]
    """Depth d: [B, nodes_d] cost-to-go V_d of each node (after the min over controls)."""
    root_values: Tensor
    """[B, C] cost of each root control (C = 1 unless an input set was enumerated)."""
    expected_cost: Tensor
    """[B] V_0: the total expected cost of each root."""
    valid: Tensor
    """[B] bool: False if any belief of that root's tree (the penalty's own beliefs too, with ``penalty_prediction``) lost
    positive definiteness, at a node that can be reached."""
    predicted: list = None
    """Depth d < N: the predicted beliefs [B, nodes_d, C] (the state at depth d + 1 before its measurement)."""
    penalties: list | None = None
    """Depth d < N: [B, nodes_d, C] the ``stage_penalty`` part of each stage cost; None without one."""
    penalized: list | None = None
    """Depth d < N: the beliefs [B, nodes_d, C] the ``stage_penalty`` was evaluated on: ``predicted``, or with
    ``penalty_prediction`` "open-loop" or "hypothesis" the beliefs predicted along each node's path without the
    tree's measurement updates since the root (``expand_tree``); None without a penalty."""

    @property
    def horizon(self) -> int:
        return len(self.stage_costs)


PENALTY_BELIEF_MEMORY = {None: (1, 1), "tree": (5, 4), "open-loop": (5, 3), "hypothesis": (21, 10)}
"""The tree's memory with a chance penalty, against the plain tree's (None: no penalty), by the beliefs it is evaluated
on: the tree's own ("tree"), beliefs of its own beside them ("open-loop"), and those with their own update too
("hypothesis"). Measured on the tunnel, N = 10, as the bytes autograd saves for the backward pass per node: a penalty
on the tree's own beliefs 1.22-1.24 times the plain tree's (one component and two), "open-loop" 1.24-1.29 times that,
"hypothesis" 1.60-1.68 times that."""
SMALL_TREE_BYTES = 2**28
"""Trees estimated below this size are built without checking the available memory."""


def check_tree_size(horizon: int, branches: int, roots: int, state_dim: int, dtype: torch.dtype,
                    controls_per_node: int = 1, budget: int | None = None, device=None, components: int = 1,
                    penalty_beliefs: str | None = None) -> int:
    """Estimate the peak memory of one forward + backward pass over the tree and refuse a tree that
    does not fit, with the numbers. Returns the estimate in bytes.

    About ``3 (2n+1)(n + n^2)`` numbers per belief node: the belief, its sigma points and what
    autograd keeps (measured peaks on the tunnel, n = 2, float64: 380-770 bytes per node; the
    estimate, 720, errs on the safe side). ``budget`` defaults to 80% of the memory available now
    on ``device`` (host memory, or the GPU's free memory for CUDA). A mixture node of ``components``
    components counts that many times. A chance penalty scales it by ``PENALTY_BELIEF_MEMORY``:
    ``penalty_beliefs`` names the beliefs it is evaluated on (``penalty_beliefs(prediction, rule, horizon)``), None
    where the tree has no penalty.
    """
    nodes = roots * sum(tree_nodes(horizon, branches, controls_per_node))
    itemsize = torch.empty((), dtype=dtype).element_size()
    estimate = nodes * components * itemsize * 3 * (2 * state_dim + 1) * (state_dim + state_dim**2)
    if penalty_beliefs not in PENALTY_BELIEF_MEMORY:
        raise ValueError(f"check_tree_size: penalty_beliefs must be one of {tuple(PENALTY_BELIEF_MEMORY)}, got "
                         f"{penalty_beliefs!r}")
    numerator, denominator = PENALTY_BELIEF_MEMORY[penalty_beliefs]
    estimate = estimate * numerator // denominator
    if budget is None and estimate < SMALL_TREE_BYTES:
        return estimate  # no need to ask the OS (this runs on every kernel call)
    if budget is None:
        available = available_memory(device)
        budget = None if available is None else int(0.8 * available)
    if budget is not None and estimate > budget:
        raise ValueError(f"belief tree too large: {nodes:,} nodes ({roots} roots x "
                         f"{nodes // max(roots, 1):,} per root: horizon {horizon}, {branches} branches"
                         f"{f', {controls_per_node} inputs' if controls_per_node > 1 else ''} per node) need about "
                         f"{estimate / 2**30:.1f} GiB, more than the {budget / 2**30:.1f} GiB available; "
                         "shorten the horizon or use fewer branches")
    return estimate


def _controls_per_depth(controls: Tensor, batch: int, horizon: int, branches: int, m: int) -> list[Tensor]:
    """Split [B, N, m] or [B, T, m] controls into per-depth tensors [B, nodes_d or 1, 1, m]."""
    per_node = tree_control_count(horizon, branches)
    if controls.ndim != 3 or controls.shape[0] != batch or controls.shape[2] != m \
            or controls.shape[1] not in (horizon, per_node):
        raise ValueError(f"controls: expected [B={batch}, N={horizon}, m={m}] (a sequence) or "
                         f"[B={batch}, T={per_node}, m={m}] (per-node tree controls), got {tuple(controls.shape)}")
    if controls.shape[1] == horizon:  # a sequence (also the per-node layout when L = 1)
        return [u[:, None, None, :] for u in controls.unbind(1)]
    sizes = _nodes_per_depth(horizon, branches)[:-1]
    return [u.unsqueeze(-2) for u in controls.split(sizes, dim=1)]


def depth_step(ukf: UKF | GaussianSumUKF, rule: MeasurementRule, node, u: Tensor, k: int):
    """One depth of the tree: the expected stage cost, the UKF prediction and the branch updates.

    node: beliefs [...] (Gaussians, or mixtures on a ``GaussianSumUKF`` bank), u: [..., m] broadcasting
    against them. Returns the stage cost [...], the predicted beliefs [...], the posteriors [..., L] and the
    branch weights ([L], or [..., L] where they vary per node).
    """
    stage = ukf.expected_stage_cost(node, u, k)
    predicted = ukf.predict(node, u, k)
    if not rule.updates:
        return stage, predicted, predicted.unsqueeze(-1), torch.ones(1, dtype=stage.dtype, device=stage.device)
    prediction = ukf.predict_measurement(predicted, k + 1)
    ys, weights = rule.points(ukf, predicted, prediction, k + 1)  # [..., L, p], [L] or [..., L]
    return stage, predicted, ukf.correct_branches(predicted, prediction, ys), weights


def _parts(belief) -> tuple[Tensor, ...]:
    """The tensors of a belief: (mean, cov, valid) or (log_weights, means, covs, valid)."""
    if isinstance(belief, GaussianMixture):
        return belief.log_weights, belief.means, belief.covs, belief.valid
    return belief.mean, belief.cov, belief.valid


def penalty_beliefs_differ(rule: MeasurementRule, horizon: int) -> bool:
    """Whether a chance penalty on the open-loop or per-hypothesis beliefs evaluates beliefs of its own at some
    depth: only below a depth whose rule updates on a measurement do they differ from the tree's (OLF's never do)."""
    return any(rule.at_depth(d).updates for d in range(horizon - 1))


def penalty_beliefs(prediction: str | None, rule: MeasurementRule, horizon: int) -> str | None:
    """What a tree of ``rule`` and ``horizon`` evaluates a penalty of ``prediction`` on (``check_tree_size``'s
    ``penalty_beliefs``): ``prediction`` where its beliefs differ from the tree's, else "tree"; None (no penalty)
    for None."""
    if prediction is None:
        return None
    return prediction if prediction != "tree" and penalty_beliefs_differ(rule, horizon) else "tree"


def _children(belief, batch: int, controls: int, branches: int):
    """Beliefs [B, nodes, C] (or broadcasting to it), each repeated for its L branches: [B, nodes * C * L], in the
    order of the tree's children."""
    parts = _parts(belief)
    nodes = max(t.shape[1] for t in parts)
    full = [t.expand(batch, nodes, controls, *t.shape[3:]) for t in parts]  # parts: batch dims, then event dims
    return _belief(tuple(t.unsqueeze(3).expand(*t.shape[:3], branches, *t.shape[3:]).reshape(batch, -1, *t.shape[3:])
                         for t in full))


def _belief(parts: tuple[Tensor, ...]):
    return GaussianMixture(*parts) if len(parts) == 4 else Gaussian(*parts)


COMPILE_RECOMPILE_LIMIT = 64
"""torch._dynamo's recompile limit while torchclf compiles (its default, 8, counts every filter and rule that
shares ``depth_step``'s code; past it dynamo would silently run eagerly)."""


COMPILE_OPTIONS = {"cpp.simdlen": 0}
"""Inductor's settings for the depth step: scalar C++ loops, no SIMD vectors. The step's tensors are a few numbers
per node, so vector code buys nothing and costs compile time: on the 2-core CPU (tunnel, N = 10, one run each) the
cold compile took 87 s against 120 s with vectors, and a plan 174.5 ms against 195.4 ms (one robot), 554 ms against
639 ms (50 robots)."""


CACHE_VARIABLE = "TORCHCLF_CACHE"
"""The environment variable that names torchclf's cache folder (default ``~/.cache/torchclf``)."""


def use_cache_folder() -> Path | None:
    """Keep inductor's compiled artifacts in ``$TORCHCLF_CACHE/inductor`` (default ``~/.cache/torchclf/inductor``),
    where they outlive the temporary folder inductor uses by default, so a machine compiles each graph once (a new
    process then loads it: ``torchclf compile CONFIG`` fills it). A ``TORCHINDUCTOR_CACHE_DIR`` the user set is left
    alone, and a folder that cannot be created leaves inductor's own (a warning): None is returned then. Called before
    torchclf's first compile; the choice holds for the process (it is written into its environment, which child
    processes inherit)."""
    if _CACHE_SET:
        return _CACHE_SET[0]
    current = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if current is not None and os.path.abspath(current) != _inductor_default():
        return None
    folder = Path(os.environ.get(CACHE_VARIABLE) or Path.home() / ".cache" / "torchclf").expanduser().absolute()
    folder = folder / "inductor"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (OSError, RuntimeError) as error:  # RuntimeError: no home folder to expand
        log.warning("torchclf: cannot create the compile cache folder %s (%s); inductor's own is used", folder, error)
        return None
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(folder)
    _CACHE_SET.append(folder)
    return folder


_CACHE_SET: list[Path] = []  # the folder this process chose (empty: none chosen yet, or none of torchclf's)


def _inductor_default() -> str | None:
    """Inductor's own default cache folder (which importing torch._dynamo already writes into the environment)."""
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:  # an older torch: any folder set counts as the user's
        return None
    return os.path.abspath(default_cache_dir())


COMPILED_MIN_ROWS = 32
"""The fewest rows a compiled graph is called with (fewer are padded with copies of the first). The batch dimension
is declared at least this large, so that no size test inside a graph depends on it: inductor writes a product with
an inner dimension of one (``u @ B.T`` with one input) as a broadcast when both operands have at most 32 elements
together, which would guard on the rows and compile a second graph per range; a batch of one would be specialised."""
COMPILED_MAX_ROWS = 1 << 40  # the declared range needs an upper end too; any batch that fits in memory is below it


def _mark_batch_dynamic(t: Tensor) -> Tensor:
    """Mark the batch dimension of a compiled step's input dynamic (at least ``COMPILED_MIN_ROWS``) and its event
    dimensions static (under ``dynamic=True`` they would be symbolic too, and the kernels slower)."""
    torch._dynamo.mark_dynamic(t, 0, min=COMPILED_MIN_ROWS, max=COMPILED_MAX_ROWS)
    for dim in range(1, t.ndim):
        torch._dynamo.mark_static(t, dim)
    return t


def _padded(tensors: tuple[Tensor, ...], rows: int) -> tuple[Tensor, ...]:
    """``tensors`` (batch [rows]) padded to ``COMPILED_MIN_ROWS`` rows with copies of the first row where fewer."""
    if rows >= COMPILED_MIN_ROWS:
        return tuple(tensors)
    return tuple(torch.cat([t, t[:1].expand(COMPILED_MIN_ROWS - rows, *t.shape[1:])]) for t in tensors)


def _compiled(function, mode: str | None):
    """``function`` compiled as torchclf compiles its kernels: inductor, ``fullgraph=True``, torchclf's cache folder
    and recompile limit; ``dynamic=True`` makes the time step k symbolic from the first compile (an int is otherwise
    specialised, and the first other k recompiles); ``_mark_batch_dynamic`` keeps the event dimensions static."""
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, COMPILE_RECOMPILE_LIMIT)
    use_cache_folder()
    return torch.compile(function, fullgraph=True, dynamic=True, mode=mode,
                         options=None if mode is not None else COMPILE_OPTIONS)


def _shared(system, key: tuple, build):
    """The object ``build()`` made for ``key`` on ``system``, built once (it lives as long as the system object)."""
    per_system = _SHARED_STEPS.setdefault(system, {})
    if key not in per_system:
        per_system[key] = build()
    return per_system[key]


_SHARED_STEPS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # system -> {(filter type, settings, rule): step}


class CompiledDepthStep:
    """``depth_step`` for one filter and rule, compiled by ``torch.compile`` (inductor, ``fullgraph=True``).

    The tree's nodes and their controls are flattened into one batch dimension [M = B * nodes * C], marked
    dynamic (at least ``COMPILED_MIN_ROWS``, the event dimensions static, the time step k symbolic), so one graph
    serves every depth, number of roots, stencil size and time step. It always runs with a gradient, the controls
    and the beliefs' tensors marked as needing one as they do below the root, and autograd differentiates through
    it (AOTAutograd compiles the backward as well); without grad mode its outputs are detached. The first call of
    each new case (Gaussian or mixture nodes, dtype, device) compiles the graph with its backward: on a 2-core CPU
    30-45 s cold, seconds from inductor's on-disk cache; ``compile_seconds`` sums it up.
    """

    def __init__(self, ukf: UKF, rule: MeasurementRule, mode: str | None = None):
        self.ukf, self.rule = ukf, rule
        self.compile_seconds = 0.0
        self.compiled_cases: list[str] = []
        self._needs_grad: dict[str, tuple[bool, ...]] = {}
        self.calls = 0
        """Compiled forward calls so far (one per depth of every evaluation; their backward passes come on top)."""
        bank = GaussianSumUKF.bank(ukf)

        def flat_step(parts: tuple[Tensor, ...], u: Tensor, k: int):
            node = _belief(parts)
            stage, predicted, posterior, weights = depth_step(bank if len(parts) == 4 else ukf, rule, node, u, k)
            return stage, _parts(predicted), _parts(posterior), weights

        self._eager = flat_step
        self._step = _compiled(flat_step, mode)

    @classmethod
    def shared(cls, ukf: UKF, rule: MeasurementRule) -> "CompiledDepthStep":
        """The compiled step of this filter's system, unscented settings and rule, built once and shared by
        every planner on the same system object (each compile costs seconds to tens of seconds). Like dynamo's
        own code cache, it lives as long as the process (the step refers to its system)."""
        return _shared(ukf.system, (type(ukf), ukf.settings, rule), lambda: cls(ukf, rule))

    def matches(self, ukf: UKF, rule: MeasurementRule) -> bool:
        """True if this step computes what ``ukf`` and ``rule`` compute (same system object, settings, rule)."""
        return (ukf is self.ukf or (type(ukf) is type(self.ukf) and ukf.system is self.ukf.system
                                    and ukf.settings == self.ukf.settings)) and rule == self.rule

    def _compile(self, case: str, flat: tuple[Tensor, ...], flat_u: Tensor, k: int) -> None:
        """Compile the graph of a new case with its backward now (AOTAutograd would otherwise compile the backward
        lazily, at the first backward pass), and time it. One eager call first fills the constant caches that the
        graph reads (rule points, UKF maps) and tells which of the beliefs' tensors carry a gradient below the root
        depth: every call marks its inputs so, the root depth's too (one graph for every depth)."""
        tick = time.perf_counter()
        with torch.enable_grad():
            _, _, posterior, _ = self._eager(tuple(t.detach() for t in flat), flat_u.detach().requires_grad_(True), k)
            self._needs_grad[case] = tuple(t.requires_grad for t in posterior)
            parts, u = self._marked(case, tuple(t.detach().clone() for t in flat), flat_u.detach().clone())
            outputs = torch.utils._pytree.tree_leaves(self._step(parts, u, k))
            total = sum(o.sum() for o in outputs if o.is_floating_point() and o.requires_grad)
            torch.autograd.grad(total, [t for t in (*parts, u) if t.requires_grad], allow_unused=True)
        seconds = time.perf_counter() - tick
        self.compiled_cases.append(case)
        self.compile_seconds += seconds
        log.info("compiled the belief-tree depth step (%s, %s; with its backward) in %.1f s",
                 case, type(self.rule).__name__, seconds)

    def _marked(self, case: str, parts: tuple[Tensor, ...], u: Tensor) -> tuple[tuple[Tensor, ...], Tensor]:
        """The graph's inputs: the controls and the beliefs' tensors that carry a gradient below the root marked as
        needing one (a tensor without a gradient of its own becomes a leaf, whose gradient nobody reads), the
        batch dimension dynamic."""
        def mark(t: Tensor, grad: bool) -> Tensor:
            return _mark_batch_dynamic(t if t.requires_grad or not grad else t.detach().requires_grad_(True))

        return tuple(mark(t, grad) for t, grad in zip(parts, self._needs_grad[case])), mark(u, True)

    def flat(self, parts: tuple[Tensor, ...], u: Tensor, k: int):
        """``depth_step`` of flat nodes: the belief's tensors with batch [M] and u [M, m] -> stage [M], the predicted
        belief's tensors [M], the posteriors' [M, L] and the weights ([L] or [M, L]). Differentiable in grad mode;
        the graph always runs with a gradient (one graph per case), and its outputs are detached where no input
        needs one."""
        rows = u.shape[0]
        gradient = torch.is_grad_enabled() and any(t.requires_grad for t in (*parts, u))
        # contiguous inputs: the graph is guarded on strides, and expanded (stride-0) views would each recompile
        *parts, u = (t.contiguous() if gradient else t.detach().contiguous() for t in _padded((*parts, u), rows))
        parts = tuple(parts)
        case = f"{'mixture' if len(parts) == 4 else 'gaussian'} {u.dtype} {u.device}"
        if case not in self.compiled_cases:
            self._compile(case, parts, u, k)
        self.calls += 1
        with torch.enable_grad():
            stage, predicted, posterior, weights = self._step(*self._marked(case, parts, u), k)
        outputs = stage, predicted, posterior, weights
        if not gradient:
            outputs = torch.utils._pytree.tree_map(Tensor.detach, outputs)
        if rows < COMPILED_MIN_ROWS:
            outputs = torch.utils._pytree.tree_map(lambda t: t[:rows], outputs[:3]) + \
                (outputs[3][:rows] if outputs[3].ndim > 1 else outputs[3],)
        return outputs

    def __call__(self, node, u: Tensor, controls_per_node: int, k: int):
        """``depth_step`` of nodes [B, nodes, 1] under u [B, nodes or 1, C, m]: stage [B, nodes, C], predicted
        [B, nodes, C], posterior [B, nodes, C, L], weights [L] or [B, nodes, C, L]."""
        batch, nodes = node.batch_shape[:2]
        C = controls_per_node
        flat = tuple(t.expand(batch, nodes, C, *t.shape[3:]).reshape(-1, *t.shape[3:]) for t in _parts(node))
        flat_u = u.expand(batch, nodes, C, u.shape[-1]).reshape(-1, u.shape[-1])
        stage, predicted, posterior, weights = self.flat(flat, flat_u, k)
        shape = (batch, nodes, C)
        predicted = _belief(tuple(t.reshape(*shape, *t.shape[1:]) for t in predicted))
        posterior = _belief(tuple(t.reshape(*shape, *t.shape[1:]) for t in posterior))
        if weights.ndim > 1:
            weights = weights.reshape(*shape, weights.shape[-1])
        return stage.reshape(shape), predicted, posterior, weights


class ChainSummary(NamedTuple):
    """What ``CompiledChain`` returns of a chain's ``BeliefTree`` (the same fields)."""

    expected_cost: Tensor
    """[R] V_0 of each root."""
    valid: Tensor
    """[R] bool: every belief of the chain stayed positive definite."""
    path_weights: list[Tensor]
    """Depth d = 0..N: [R, 1] the path probability of the chain's node (1 unless a rule weighs its one branch)."""


CHAIN_BLOCK = 2
"""The most depths of a chain in one compiled call (``CompiledChain``): the depths per call are the largest divisor of
the horizon up to this. Compile time grows with the depths in a graph, the call overhead per evaluation with the
calls; measured on the 2-core CPU (tunnel, N = 10, 55 rows, value + gradient): see ``docs/results/planners.md``."""


def chain_block(horizon: int, most: int = CHAIN_BLOCK) -> int:
    """Depths per compiled call of a chain of ``horizon`` steps: the largest divisor of the horizon up to ``most``."""
    return max(d for d in range(1, min(most, horizon) + 1) if horizon % d == 0)


class ChainBlock:
    """``block`` depths of a chain as one graph compiled by ``torch.compile`` (inductor, ``fullgraph=True``), for one
    filter and one single-branch rule: the roots' tensors [R] and controls [R, block, m] at step k -> the depths' stage
    costs [R, block], branch weights [R, block] and the last posteriors' tensors [R]. One graph serves every number of
    rows and start step (the batch dimension and k are symbolic), and every horizon the block divides. Every call runs
    it with a gradient (evaluations without one too, the first block with the roots' tensors marked as the later
    blocks' are), so a belief kind compiles one graph, with its backward."""

    def __init__(self, ukf: UKF, rule: MeasurementRule, block: int, mode: str | None = None):
        if rule.at_depth(0) != rule or rule.branches(ukf.system.measurement_dim, 1) != 1:
            raise ValueError(f"ChainBlock: needs a rule of one branch, the same at every depth; got {rule!r}")
        self.ukf, self.rule, self.block = ukf, rule, block
        self.compile_seconds = 0.0
        self.compiled_cases: list[str] = []
        self.calls = 0
        """Compiled calls so far, of every chain that uses this block (the backward passes come on top)."""
        self._needs_grad: dict[str, tuple[bool, ...]] = {}
        bank = GaussianSumUKF.bank(ukf)

        def run_block(parts: tuple[Tensor, ...], controls: Tensor, k: int):
            belief, rows = _belief(parts), controls.shape[0]
            stages, weights = [], []
            for depth in range(block):
                stage, _, posterior, weight = depth_step(bank if len(parts) == 4 else ukf, rule, belief,
                                                         controls[:, depth], k + depth)
                belief = posterior.reshape(rows)
                stages.append(stage)
                weights.append(weight.reshape(-1).expand(rows))
            return torch.stack(stages, -1), torch.stack(weights, -1), _parts(belief)

        self._eager = run_block
        self._compiled = _compiled(run_block, mode)

    @classmethod
    def shared(cls, ukf: UKF, rule: MeasurementRule, block: int) -> "ChainBlock":
        """The block of this filter's system, settings and rule, built once and shared by every chain and planner on
        the same system object (as ``CompiledDepthStep.shared``)."""
        return _shared(ukf.system, (cls, type(ukf), ukf.settings, rule, block), lambda: cls(ukf, rule, block))

    def case(self, parts: tuple[Tensor, ...]) -> str:
        return f"{'mixture' if len(parts) == 4 else 'gaussian'} {parts[-2].dtype} {parts[-2].device}"

    def prepare(self, parts: tuple[Tensor, ...], controls: Tensor, k: int) -> tuple[bool, ...]:
        """Compile the belief kind of ``parts`` where it is new; returns which of the beliefs' tensors carry a gradient
        into a block (as a block's outputs do): the roots' tensors are to be marked so."""
        case = self.case(parts)
        if case not in self.compiled_cases:
            self._compile(case, parts, controls, k)
        return self._needs_grad[case]

    def __call__(self, parts: tuple[Tensor, ...], controls: Tensor, k: int):
        """One block, of a belief kind ``prepare`` compiled. parts: the beliefs' tensors [R] (R >= COMPILED_MIN_ROWS),
        marked as ``prepare`` says; controls [R, block, m]; call in grad mode."""
        self.calls += 1
        return self._compiled(tuple(_mark_batch_dynamic(t) for t in parts), _mark_batch_dynamic(controls), k)

    def _compile(self, case: str, parts: tuple[Tensor, ...], controls: Tensor, k: int) -> None:
        """Compile the graph and its backward now, and time it: one eager call first fills the constant caches the
        graph reads and tells which of the beliefs' tensors need a gradient after a block."""
        tick = time.perf_counter()
        with torch.enable_grad():
            _, _, after = self._eager(tuple(t.detach() for t in parts), controls.detach().requires_grad_(True), k)
            self._needs_grad[case] = tuple(t.requires_grad for t in after)
            inputs = tuple(_mark_batch_dynamic(t.detach().clone().requires_grad_(grad))
                           for t, grad in zip(parts, self._needs_grad[case]))
            leaf = _mark_batch_dynamic(controls.detach().clone().requires_grad_(True))
            stage, _, out = self._compiled(inputs, leaf, k)
            total = stage.sum() + sum(t.sum() for t in out if t.requires_grad)
            torch.autograd.grad(total, [t for t in (*inputs, leaf) if t.requires_grad])
        seconds = time.perf_counter() - tick
        self.compiled_cases.append(case)
        self.compile_seconds += seconds
        log.info("compiled the belief-tree chain block (%s, %s, %d depths, with its backward) in %.1f s", case,
                 type(self.rule).__name__, self.block, seconds)


class CompiledChain:
    """The expected cost, validity and path weights of chains (``expand_tree`` with one branch and one control per
    node at every depth and no penalty: ``Expected()`` or ``NoMeasurement()`` trees) in a few compiled calls: N / block
    calls of a ``ChainBlock`` (and as many in the backward pass), the value recursion over the depths' stage costs
    eager. Against ``CompiledDepthStep`` (one compiled call per depth, with the tree layout's eager reshapes between
    them) the call overhead and the eager code per evaluation shrink by about the block size."""

    def __init__(self, ukf: UKF, rule: MeasurementRule, horizon: int, aggregation: Aggregation = "mean",
                 block: int | None = None):
        block = chain_block(horizon) if block is None else block
        if not (isinstance(block, int) and 1 <= block <= horizon and horizon % block == 0):
            raise ValueError(f"CompiledChain: block must divide the horizon {horizon}, got {block!r}")
        if not CompiledChain.applies(rule, horizon, 1, ukf.system.measurement_dim):
            raise ValueError(f"CompiledChain: {rule!r} over {horizon} steps is not a chain of one rule")
        check_aggregation(aggregation)
        self.ukf, self.rule, self.horizon, self.aggregation = ukf, rule.at_depth(0), horizon, aggregation
        self.graph = ChainBlock.shared(ukf, self.rule, block)

    @property
    def block(self) -> int:
        return self.graph.block

    @property
    def compile_seconds(self) -> float:
        """Seconds its block's compiles took (shared with the other chains of that block)."""
        return self.graph.compile_seconds

    @property
    def compiled_cases(self) -> list[str]:
        return self.graph.compiled_cases

    @property
    def calls(self) -> int:
        """Compiled calls of its block so far (N / block per evaluation; shared with the other chains of that block;
        the backward passes come on top)."""
        return self.graph.calls

    @classmethod
    def shared(cls, ukf: UKF, rule: MeasurementRule, horizon: int, aggregation: Aggregation = "mean") -> "CompiledChain":
        """The compiled chain of this filter's system, settings, rule, horizon and aggregation, built once per
        system object; its block graph is shared with every horizon the block divides."""
        return _shared(ukf.system, (cls, type(ukf), ukf.settings, rule.at_depth(0), horizon, aggregation),
                       lambda: cls(ukf, rule, horizon, aggregation))

    @staticmethod
    def applies(rule: MeasurementRule, horizon: int, components: int, measurement_dim: int) -> bool:
        """Whether the trees of ``rule`` over ``horizon`` from roots of ``components`` components are chains of one
        rule at every depth (what a ``CompiledChain`` evaluates)."""
        return all(rule.at_depth(d) == rule.at_depth(0) for d in range(horizon)) and \
            _is_chain(True, None, horizon, rule.depth_branches(measurement_dim, components, horizon))

    def __call__(self, root, controls: Tensor, k: int) -> "ChainSummary":
        """The ``ChainSummary`` of the chains from ``root`` (Gaussians or mixtures, batch [R]) under ``controls``
        [R, N, m] at step k; its cost is differentiable in ``controls`` in grad mode where they need a gradient (not
        in the root)."""
        system = self.ukf.system
        if len(root.batch_shape) != 1 or controls.ndim != 3 or \
                controls.shape != (root.batch_shape[0], self.horizon, system.input_dim):
            raise ValueError(f"CompiledChain: expected roots [R] and controls [R, N={self.horizon}, "
                             f"m={system.input_dim}], got roots {tuple(root.batch_shape)} and controls "
                             f"{tuple(controls.shape)}")
        components = root.components if isinstance(root, GaussianMixture) else 1
        if not CompiledChain.applies(self.rule, self.horizon, components, system.measurement_dim):
            raise ValueError(f"CompiledChain: a {components}-component root branches under {self.rule!r}")
        check_tree_size(self.horizon, 1, root.batch_shape[0], system.state_dim, root.dtype, device=root.device,
                        components=components)
        if isinstance(root, GaussianMixture):
            root = root.with_unused_filled()
        ukf = GaussianSumUKF.bank(self.ukf) if isinstance(root, GaussianMixture) else self.ukf
        parts, rows = _parts(root), controls.shape[0]
        *parts, controls = _padded((*parts, controls), rows)
        parts = tuple(t.detach().contiguous() for t in parts)
        gradient = torch.is_grad_enabled() and controls.requires_grad
        if not gradient:
            controls = controls.detach().requires_grad_(True)  # the graph is the one with a gradient
        stages, weights = [], []
        with torch.enable_grad():
            for start in range(0, self.horizon, self.block):
                block = controls[:, start:start + self.block].contiguous()
                if start == 0:  # the roots' tensors as a later block receives them (one graph for every block)
                    parts = tuple(t.requires_grad_(grad) for t, grad in zip(parts, self.graph.prepare(parts, block, k)))
                stage, weight, parts = self.graph(parts, block, k + start)
                stages.append(stage)
                weights.append(weight)
            stage, weight = torch.cat(stages, -1)[:rows], torch.cat(weights, -1)[:rows]  # [R, N]
            leaf = _belief(tuple(t[:rows] for t in parts))
            value = ukf.expected_terminal_cost(leaf)
            for depth in reversed(range(self.horizon)):
                value = stage[:, depth] + aggregate(value[:, None], weight[:, depth, None], self.aggregation)
        if not gradient:
            value = value.detach()
        paths = torch.cat([torch.ones_like(weight[:, :1]), weight], -1).detach().cumprod(-1)  # [R, N + 1]
        valid = leaf.valid | (paths[:, -1] == 0)  # a leaf that cannot be reached does not invalidate its root
        return ChainSummary(value, valid, list(paths.split(1, dim=-1)))


def expand_tree(ukf: UKF, rule: MeasurementRule, root: Gaussian | GaussianMixture, horizon: int, *,
                controls: Tensor | None = None, input_set: Tensor | None = None,
                start_step: int = 0, aggregation: Aggregation = "mean",
                stage_penalty: Callable[[object, int, int], Tensor] | None = None,
                penalty_prediction: str | None = None,
                step: "CompiledDepthStep | None" = None) -> BeliefTree:
    """Roll out the belief tree of ``horizon`` steps from ``root`` (batch [B]).

    Args:
        ukf: the filter (and through it the system) used at every node.
        rule: representative-measurement rule; ``NoMeasurement()`` never updates.
        root: beliefs with batch shape [B]: Gaussians, or mixtures of K components (then every
            node is a K-component mixture, run on ``GaussianSumUKF.bank(ukf)``).
        horizon: N >= 1.
        controls: [B, N, m] sequence or [B, T, m] per-node controls (module docstring).
        input_set: [M, m] finite inputs enumerated at every node (instead of controls).
        start_step: time index k of the root; depth d is at time k + d.
        aggregation: "mean" (expectation over branches), "worst" (max over branches) or "cvar-ALPHA" (the mean
            of the costliest branches of probability ALPHA; ``rules.cvar``).
        stage_penalty: ``penalty(predicted [B, nodes_d, C], d, k + d + 1) -> [B, nodes_d, C]``, added to the
            stage cost of each node and control (e.g. ``chance.ChancePenalty``: a chance constraint on the
            predicted state); it then counts with the node's path probability like every cost.
        penalty_prediction: which belief ``stage_penalty`` is evaluated on at each node (None: the penalty's own
            ``prediction``, "tree" if it has none): "tree", the node's predicted belief; "open-loop", the belief
            predicted along the node's path (its inputs) with no measurement update since the root; "hypothesis",
            the belief predicted along the path with every component updated, at each depth whose rule updates, at
            its own expected measurement h(m_i) (``correct_expected``), as its own filter would be if it were the
            truth. Along a branch of anticipated measurements the tree's belief narrows, and with one branch per
            node (``Expected()``) the spread that the real measurements will give its mean is lost; on a mixture
            every component is also updated with the branch's measurement, which for ``Expected()`` is the
            weighted mean of the components' (so a light component is moved toward where the heavy one would be
            measured, depth after depth). The open-loop belief keeps the whole spread (conservative: feedback would
            narrow it); the hypothesis belief keeps each component on its own course. Both keep the root's
            weights. Until the first depth whose rule updates they are the tree's own beliefs (the same numbers:
            OLF's trees are unchanged); below it, one more (eager) prediction of every node, and for "hypothesis"
            one more update. A belief of theirs that loses positive definiteness invalidates its root's tree, as
            the tree's own beliefs do.
        step: a ``CompiledDepthStep`` for ``ukf`` and ``rule``: every depth's filter steps run as one compiled
            call on the flattened nodes (the same numbers as eager to rounding); None runs them eagerly.
    """
    system = ukf.system
    m, p = system.input_dim, system.measurement_dim
    if len(root.batch_shape) != 1:
        raise ValueError(f"root: expected beliefs with batch shape [B], got {tuple(root.batch_shape)}")
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: must be an integer >= 1, got {horizon!r}")
    if (controls is None) == (input_set is None):
        raise ValueError("expand_tree: pass exactly one of controls and input_set")
    components = root.components if isinstance(root, GaussianMixture) else 1
    if step is not None and not step.matches(ukf, rule.at_depth(0)):
        raise ValueError("expand_tree: the compiled step was built for another filter or measurement rule")
    if isinstance(root, GaussianMixture):
        ukf, root = GaussianSumUKF.bank(ukf), root.with_unused_filled()  # whatever unused slots hold stays out
    batch, branches = root.batch_shape[0], rule.depth_branches(p, components, horizon)
    if controls is not None:
        per_depth = _controls_per_depth(controls, batch, horizon, branches, m)
        controls_per_node = 1
    else:
        if input_set.ndim != 2 or input_set.shape[1] != m:
            raise ValueError(f"input_set: expected [M, m={m}], got {tuple(input_set.shape)}")
        per_depth = [input_set[None, None]] * horizon
        controls_per_node = input_set.shape[0]
    if penalty_prediction is None:
        penalty_prediction = getattr(stage_penalty, "prediction", "tree")
    if penalty_prediction not in PREDICTIONS:
        raise ValueError(f"expand_tree: penalty_prediction must be one of {PREDICTIONS}, got "
                         f"{penalty_prediction!r}")
    if penalty_prediction != "tree" and stage_penalty is None:
        raise ValueError("expand_tree: penalty_prediction says where stage_penalty is evaluated, but there is none")
    kept = penalty_beliefs(None if stage_penalty is None else penalty_prediction, rule, horizon)
    own = kept not in (None, "tree")  # the penalty's beliefs are their own at some depth
    check_tree_size(horizon, branches, batch, system.state_dim, root.dtype, controls_per_node, device=root.device,
                    components=components, penalty_beliefs=kept)

    if _is_chain(controls, stage_penalty, horizon, branches):
        return _expand_chain(ukf, rule, root, controls, start_step, aggregation, step)

    belief = root.unsqueeze(-1)  # [B, 1]
    one = torch.ones(1, dtype=root.dtype, device=root.device)
    beliefs, path_weights, branch_weights, stage_costs = [belief], [one], [], []
    predicted_beliefs, penalties, penalized = [], [], []
    # [B, nodes]: the beliefs of this depth's nodes that the penalty predicts from (open-loop or per hypothesis)
    along = belief if penalty_prediction != "tree" else None
    measured = False  # whether a depth above updated on a measurement (only then do they differ from the tree's)
    along_valid = torch.ones(batch, 1, dtype=torch.bool, device=root.device)
    for depth, u in enumerate(per_depth):
        k = start_step + depth
        node = belief.unsqueeze(-1)  # [B, nodes, 1]: broadcasts against the C controls
        rule_here = rule.at_depth(depth)
        if step is None or rule_here != step.rule:  # a depth of another rule (FirstDepths) runs eagerly
            stage, predicted, posterior, weights = depth_step(ukf, rule_here, node, u, k)
        else:
            stage, predicted, posterior, weights = step(node, u, controls_per_node, k)
        stage = stage.expand(batch, -1, controls_per_node)  # [B, nodes, C]
        predicted_beliefs.append(predicted)  # [B, nodes, C]
        if stage_penalty is not None:
            constrained = predicted
            if along is not None:  # [B, nodes, C], then its children [B, nodes * C * L]
                if measured:
                    constrained = ukf.predict(along.unsqueeze(-1), u, k)
                    # as for the tree's own beliefs, a node that cannot be reached (path weight 0) does not count
                    reach = path_weights[-1]  # [nodes], or [B, nodes] where the branch weights vary per node
                    unreachable = (reach == 0).reshape(*(reach.shape if reach.ndim == 2 else (1, -1)), 1)
                    ok = constrained.valid.expand(batch, -1, controls_per_node) | unreachable
                    along_valid = along_valid & ok.reshape(batch, -1).all(-1, keepdim=True)
                if own and depth + 1 < horizon:  # else no depth below evaluates them
                    child = constrained
                    if penalty_prediction == "hypothesis" and rule_here.updates:
                        child = ukf.correct_expected(constrained, k + 1)
                    along = _children(child, batch, controls_per_node, weights.shape[-1])
            penalized.append(constrained)
            penalties.append(stage_penalty(constrained, depth, k + 1).expand(batch, -1, controls_per_node))
            stage = stage + penalties[-1]
        stage_costs.append(stage)
        measured = measured or rule_here.updates
        belief = posterior.reshape(batch, -1)
        beliefs.append(belief)
        branch_weights.append(weights)
        paths = path_weights[-1][..., None, None] * weights  # [(B,) nodes, C or 1, L]
        paths = paths.expand(*paths.shape[:-2], controls_per_node, paths.shape[-1])
        path_weights.append(paths.reshape(*paths.shape[:-3], -1))

    return _tree(ukf, beliefs, path_weights, branch_weights, stage_costs, predicted_beliefs, controls_per_node,
                 aggregation, along_valid.squeeze(-1), penalties if stage_penalty is not None else None,
                 penalized if stage_penalty is not None else None)


def _is_chain(controls: Tensor | None, stage_penalty, horizon: int, branches) -> bool:
    """Whether a tree is a chain that ``_expand_chain`` rolls out: given controls (not an input set), no penalty, and
    one branch (L = 1) at every depth."""
    return controls is not None and stage_penalty is None and all(L == 1 for L in branches_per_depth(horizon, branches))


def _expand_chain(ukf: UKF, rule: MeasurementRule, root, controls: Tensor, start_step: int, aggregation: Aggregation,
                  step: "CompiledDepthStep | None") -> BeliefTree:
    """``expand_tree`` of a chain: one control and one branch (L = 1) at every depth, no penalty. The nodes stay one
    flat batch [B] from depth to depth, without the tree layout's reshapes around each depth step (and its backward);
    the tree it returns has the general layout (views), with the same numbers."""
    batch = root.batch_shape[0]
    one = torch.ones(1, dtype=root.dtype, device=root.device)
    belief = root
    beliefs, path_weights, branch_weights, stage_costs, predicted_beliefs = [root.unsqueeze(-1)], [one], [], [], []
    for depth, u in enumerate(controls.unbind(1)):  # u [B, m]
        k = start_step + depth
        rule_here = rule.at_depth(depth)
        if step is None or rule_here != step.rule:
            stage, predicted, posterior, weights = depth_step(ukf, rule_here, belief, u, k)
        else:
            stage, predicted, posterior, weights = step.flat(_parts(belief), u, k)
            predicted, posterior = _belief(predicted), _belief(posterior)
        belief = posterior.reshape(batch)
        beliefs.append(belief.unsqueeze(-1))
        stage_costs.append(stage.view(batch, 1, 1))
        predicted_beliefs.append(predicted.reshape(batch, 1, 1))
        weights = weights if weights.ndim == 1 else weights.reshape(batch, 1, 1, -1)
        branch_weights.append(weights)
        paths = path_weights[-1][..., None, None] * weights
        path_weights.append(paths.reshape(*paths.shape[:-3], -1))
    return _tree(ukf, beliefs, path_weights, branch_weights, stage_costs, predicted_beliefs, 1, aggregation)


def _tree(ukf, beliefs: list, path_weights: list, branch_weights: list, stage_costs: list, predicted: list,
          controls_per_node: int, aggregation: Aggregation, along_valid: Tensor | None = None,
          penalties: list | None = None, penalized: list | None = None) -> BeliefTree:
    """The values V_d backwards from the leaves and the ``BeliefTree`` of a rolled-out tree (``along_valid`` [B]: the
    penalty's own beliefs stayed positive definite)."""
    belief = beliefs[-1]
    batch = belief.batch_shape[0]
    value = ukf.expected_terminal_cost(belief)  # [B, nodes_N]
    terminal_costs, node_values = value, [value]
    for stage, weights in zip(reversed(stage_costs), reversed(branch_weights)):
        children = value.reshape(*stage.shape, weights.shape[-1])  # [B, nodes, C, L]
        choices = stage + aggregate(children, weights, aggregation)  # [B, nodes, C]
        value = choices.squeeze(-1) if controls_per_node == 1 else choices.amin(-1)
        node_values.append(value)
    node_values.reverse()
    if any(w.ndim == 2 for w in path_weights):  # per-node branch weights: every depth per root, [B, nodes_d]
        path_weights = [w.expand(batch, -1) for w in path_weights]
    # a leaf that cannot be reached (path weight 0: an impossible hypothesis) does not invalidate its root
    reachable = belief.valid.reshape(batch, -1) | (path_weights[-1] == 0)
    valid = reachable.all(-1) if along_valid is None else reachable.all(-1) & along_valid
    return BeliefTree(beliefs=beliefs, path_weights=path_weights, branch_weights=branch_weights,
                      stage_costs=stage_costs, terminal_costs=terminal_costs, node_values=node_values,
                      root_values=choices[:, 0], expected_cost=value[:, 0], valid=valid,
                      predicted=predicted, penalties=penalties, penalized=penalized)
