"""The tools people use today, as planners beside ours: MPPI (pytorch_mppi) and nonlinear MPC (do-mpc: CasADi and
IPOPT), both certainty-equivalent on the estimate's mean (on a mixture: the most probable component's mean).

They are optional (``pip install -e ".[peers]"``) and imported only when such a planner is built. Neither
anticipates measurements, so neither can value information: in the tunnel, where the sensor cannot tell the
walls apart at the centre, that is exactly what the comparison shows.
"""

from __future__ import annotations

import copy

import importlib
import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian
from ..models.system import System
from ..optimizers.base import check_integer
from .base import Planner, PlanResult, PlanStatus, check_belief_batch, full_status
from .lqg import require_quadratic_cost

PEERS_INSTALL = 'pip install -e ".[peers]"'


def import_peer(module: str, package: str, planner: str):
    """``module``, or an ImportError that says how to install it."""
    try:
        with warnings.catch_warnings():  # do-mpc announces the optional features it lacks (ONNX, OPC UA)
            warnings.filterwarnings("ignore", category=UserWarning, module=module)
            return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"{planner} needs the optional package {package}: install the peers extra, {PEERS_INSTALL} "
                          f"(or pip install {package})") from None


def _positive(owner: str, name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{owner}.{name}: must be a finite number > 0, got {value!r}")


def _trajectory_cost(system: System, mean: Tensor, controls: Tensor, k: int) -> Tensor:
    """The certainty-equivalent cost of the input sequence controls [B, N, m] from the means [B, n] at step k."""
    cost, x, total = system.cost, mean, torch.zeros(mean.shape[0], dtype=mean.dtype, device=mean.device)
    with torch.no_grad():
        for d in range(controls.shape[1]):
            total = total + cost.stage(x, controls[:, d], k + d)
            x = system.dynamics(x, controls[:, d], k + d)
        return total + cost.terminal(x)


class _PeerPlanner(Planner):
    """Certainty equivalence on the mean of the belief's heaviest component."""

    @property
    def mixture_view(self) -> str:
        return "dominant"


@dataclass(frozen=True)
class MPPISettings:
    """Settings of the MPPI peer (pytorch_mppi), planning on the estimate's mean. The defaults were chosen on
    configs/peers.toml (50 x 50, the tunnel) over temperature in {0.1, 1} and noise in {0.05, 0.1}: the lowest mean
    cost on seed 0 (65.79 against 66.13, 66.89, 71.61) and on seeds 0-2 pooled (59.04 against 62.09, 63.34,
    68.90)."""

    horizon: int = 10
    """Planning horizon T."""
    samples: int = 256
    """Sampled input sequences K per plan."""
    temperature: float = 1.0
    """lambda: how sharply the sampled costs are weighted (smaller: closer to the best sample)."""
    noise: float = 0.1
    """Standard deviation of the input perturbations, in input units."""
    seed: int = 0
    """Seed of the samples: robot b at step k draws from seed, b and k, the same for every rerun."""

    def __post_init__(self) -> None:
        check_integer("MPPISettings", "horizon", self.horizon, 1)
        check_integer("MPPISettings", "samples", self.samples, 2)
        _positive("MPPISettings", "temperature", self.temperature)
        _positive("MPPISettings", "noise", self.noise)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**31:
            raise ValueError(f"MPPISettings.seed: must be an integer in [0, 2**31), got {self.seed!r}")


class MPPI(_PeerPlanner):
    """Model predictive path integral control (pytorch_mppi) on the estimate's mean, one sampler per robot (its
    ``MPPI`` class plans one state; the package's ``MPPI_Batched`` is not used here). Its samples come from
    torch's global generator, which each plan call seeds from (seed, robot, step) inside
    ``torch.random.fork_rng``: reruns are identical and nothing else's random numbers move. Its status is always
    CONVERGED (one sampling round, no convergence test) and a deadline does not change it."""

    name = "MPPI"

    def __init__(self, system: System, settings: MPPISettings | None = None):
        self.system, self.settings = system, settings or MPPISettings()
        require_quadratic_cost(system, "MPPI")
        self._mppi = import_peer("pytorch_mppi", "pytorch-mppi", "MPPI")
        self._samplers: list = []
        self._step = -1  # the plan's time step, read by the samplers' model functions
        self._calls = 0  # plan calls since the reset: each draws its own samples
        self._devices = [system.device] if torch.device(system.device).type == "cuda" else []  # restored after

    def _sampler(self, index: int):
        s, system = self.settings, self.system
        m = system.input_dim

        def dynamics(x, u, t):
            return system.dynamics(x, u, self._step + t)

        def running_cost(x, u, t):
            return system.cost.stage(x, u, self._step + t)

        def terminal_cost(states, actions):
            return system.cost.terminal(states[..., -1, :])

        with torch.random.fork_rng(devices=self._devices):
            torch.manual_seed((s.seed * 1_000_003 + index) % 2**63)
            return self._mppi.MPPI(
                dynamics, running_cost, system.state_dim,
                noise_sigma=(s.noise ** 2) * torch.eye(m, dtype=system.dtype, device=system.device),
                num_samples=s.samples, horizon=s.horizon, device=system.device, terminal_state_cost=terminal_cost,
                lambda_=s.temperature, u_min=system.input_lower, u_max=system.input_upper,
                U_init=torch.zeros(s.horizon, m, dtype=system.dtype, device=system.device),
                step_dependent_dynamics=True)

    def reset(self) -> None:
        self._samplers, self._step, self._calls = [], -1, 0

    def save_state(self):
        """The samplers' nominal sequences change in place with each plan: they are copied too."""
        return {**super().save_state(), "_samplers": copy.deepcopy(self._samplers)}

    def _plan(self, belief: Gaussian, k: int, until: float | None = None) -> PlanResult:
        # one sampling round per robot: a deadline does not change it
        batch = check_belief_batch(belief, self.system.state_dim)
        if len(self._samplers) != batch:
            self._samplers = [self._sampler(b) for b in range(batch)]
        mean = belief.mean.detach()
        shift = k != self._step  # a new step moves the nominal sequence on; a replan at the same step refines it
        self._step = k
        inputs, plans = [], []
        for b, sampler in enumerate(self._samplers):
            with torch.random.fork_rng(devices=self._devices):
                torch.manual_seed(((self.settings.seed * 1_000_003 + b) * 100_003 + k + self._calls * 7_919) % 2**63)
                inputs.append(sampler.command(mean[b], shift_nominal_trajectory=shift).reshape(-1))
            plans.append(sampler.U.clone())
        self._calls += 1
        u = self.system.clip_input(torch.stack(inputs))
        cost = _trajectory_cost(self.system, mean, self.system.clip_input(torch.stack(plans)), k)
        return PlanResult(input=u, status=full_status(batch, PlanStatus.CONVERGED, belief.device),
                          iterations=torch.ones(batch, dtype=torch.int64, device=belief.device), expected_cost=cost)


@dataclass(frozen=True)
class NMPCSettings:
    """Settings of the nonlinear MPC peer (do-mpc with IPOPT), planning on the estimate's mean."""

    horizon: int = 10
    """Planning horizon N."""
    tolerance: float = 1e-8
    """IPOPT's convergence tolerance."""
    max_iterations: int = 200
    """IPOPT's iteration limit per plan."""

    def __post_init__(self) -> None:
        check_integer("NMPCSettings", "horizon", self.horizon, 1)
        _positive("NMPCSettings", "tolerance", self.tolerance)
        check_integer("NMPCSettings", "max_iterations", self.max_iterations, 1)


class NMPC(_PeerPlanner):
    """Nonlinear MPC (do-mpc: a CasADi NLP solved by IPOPT, a local optimum) on the estimate's mean, the system's
    dynamics as its ``symbolic_dynamics``, its quadratic cost and input bounds; one warm-started solver per robot.
    The time step is a time-varying parameter of the model (do-mpc's ``_tvp``): each stage of a plan at step k sees
    its own k + d, so a time-variant system is planned on the model of each step. Its ``symbolic_dynamics`` must
    then be written with CasADi operations on k (``ca.if_else``, not Python's ``if``): one that cannot take a symbolic
    k is refused. Status MAX_ITERATIONS where IPOPT did not succeed; a deadline does not change it (IPOPT runs to its
    tolerance or iteration limit)."""

    name = "NMPC"

    def __init__(self, system: System, settings: NMPCSettings | None = None):
        self.system, self.settings = system, settings or NMPCSettings()
        self.cost = require_quadratic_cost(system, "NMPC")
        if system.symbolic_dynamics is None:
            raise ValueError(f"NMPC: the system {system.name!r} has no symbolic_dynamics (its dynamics as a CasADi "
                             "expression), which do-mpc needs")
        self._ca = import_peer("casadi", "casadi", "NMPC")
        self._do_mpc = import_peer("do_mpc", "do-mpc", "NMPC")
        self._solvers: list = []
        self._step = 0  # the plan's time step, read by the solvers' time-varying parameter
        n, m = system.state_dim, system.input_dim
        x, u, k = self._ca.SX.sym("x", n), self._ca.SX.sym("u", m), self._ca.SX.sym("k")
        if not callable(system.symbolic_dynamics):
            raise ValueError(f"NMPC: symbolic_dynamics of {system.name!r} must be a function (x, u, k, ca) -> x_next, "
                             f"got {system.symbolic_dynamics!r}")
        try:  # the model takes the step as a CasADi symbol: dynamics that branch on it in Python cannot
            following = self._ca.vertcat(system.symbolic_dynamics(x, u, k, self._ca))
        except Exception as error:  # noqa: BLE001 - whatever the user's function raises on a symbolic k
            raise ValueError(f"NMPC: the symbolic_dynamics of {system.name!r} cannot take the time step as a CasADi "
                             f"symbol ({type(error).__name__}: {error}); write its dependence on k with CasADi "
                             "operations (e.g. ca.if_else(k >= 3, a, b)), so each stage of a plan sees its own "
                             "step") from None
        if following.shape != (n, 1):
            raise ValueError(f"NMPC: symbolic_dynamics of {system.name!r} gives a next state of shape "
                             f"{following.shape}, expected ({n}, 1) (the system's {n} states)")
        self._check_agrees(self._ca.Function("f", [x, u, k], [following]))

    def _check_agrees(self, symbolic) -> None:
        """Refuse symbolic dynamics that are not the system's f: compared at the initial mean, at the input bounds and
        their midpoint, at steps 0 to 3 (a model given twice, once in torch and once in CasADi, can drift apart)."""
        system = self.system
        x = system.initial_mean.detach().cpu().double()
        low, high = (bound.detach().cpu().double().clamp(-1e3, 1e3) for bound in (system.input_lower, system.input_upper))
        for u in (low, high, 0.5 * (low + high)):
            for k in range(4):
                with torch.no_grad():
                    expected = system.dynamics(system.initial_mean, u.to(system.initial_mean), k).detach().cpu().double()
                got = torch.as_tensor(symbolic(x.numpy(), u.numpy(), k).full(), dtype=torch.float64).reshape(-1)
                tolerance = max(1e-8, 1e3 * torch.finfo(system.dtype).eps)  # the torch side in the system's dtype
                if not torch.allclose(got, expected, rtol=tolerance, atol=tolerance):
                    raise ValueError(f"NMPC: the symbolic_dynamics of {system.name!r} are not its dynamics: at the "
                                     f"initial mean, u = {u.tolist()}, k = {k} they give {got.tolist()}, the dynamics "
                                     f"{expected.tolist()} (a system changed with replace(dynamics=...) needs its "
                                     "symbolic_dynamics changed too)")

    def _solver(self):
        ca, do_mpc, system, cost, s = self._ca, self._do_mpc, self.system, self.cost, self.settings
        n, m = system.state_dim, system.input_dim
        model = do_mpc.model.Model("discrete")
        x = model.set_variable("_x", "x", shape=(n, 1))
        u = model.set_variable("_u", "u", shape=(m, 1))
        k = model.set_variable("_tvp", "k")
        model.set_rhs("x", system.symbolic_dynamics(x, u, k, ca))
        model.setup()
        numbers = lambda t: ca.DM(t.detach().cpu().double().numpy())  # noqa: E731
        Q, R, QN, target = (numbers(t) for t in (cost.state_weight, cost.input_weight, cost.terminal_weight,
                                                 cost.target.reshape(n, 1)))
        offset = x - target
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = s.horizon
        mpc.settings.t_step = 1.0
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                    "ipopt.tol": s.tolerance, "ipopt.max_iter": s.max_iterations}
        mpc.set_objective(lterm=ca.mtimes([offset.T, Q, offset]) + ca.mtimes([u.T, R, u]),
                          mterm=ca.mtimes([offset.T, QN, offset]))
        mpc.set_rterm(u=0.0)
        lower, upper = system.input_lower.cpu().double().numpy(), system.input_upper.cpu().double().numpy()
        mpc.bounds["lower", "_u", "u"] = lower.reshape(m, 1)
        mpc.bounds["upper", "_u", "u"] = upper.reshape(m, 1)
        steps = mpc.get_tvp_template()

        def step_of_each_stage(_):  # stage d of the plan at step k: k + d
            for d in range(s.horizon + 1):
                steps["_tvp", d, "k"] = self._step + d
            return steps

        mpc.set_tvp_fun(step_of_each_stage)
        with warnings.catch_warnings():  # do-mpc's checks call numpy on CasADi values, which CasADi warns about
            warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
            mpc.setup()
        return mpc

    def reset(self) -> None:
        self._solvers = []

    def save_state(self):
        """do-mpc's solvers change in place with each solve (their warm start and clock): a plan that is undone
        drops them, and the next plan builds fresh, cold-started solvers."""
        return {**super().save_state(), "_solvers": []}

    def _plan(self, belief: Gaussian, k: int, until: float | None = None) -> PlanResult:
        # one IPOPT solve per robot, to its tolerance: a deadline does not change it
        import numpy as np

        batch = check_belief_batch(belief, self.system.state_dim)
        if len(self._solvers) != batch:
            self._solvers = [self._solver() for _ in range(batch)]
        mean = belief.mean.detach()
        inputs, statuses, plans = [], [], []
        self._step = k
        for b, mpc in enumerate(self._solvers):
            x0 = mean[b].cpu().double().numpy().reshape(-1, 1)
            mpc.x0 = x0
            if not getattr(mpc, "_torchclf_warm", False):  # the first solve starts from x0; later ones are warm
                mpc.set_initial_guess()
                mpc._torchclf_warm = True
            inputs.append(np.asarray(mpc.make_step(x0)).reshape(-1))
            success = bool(mpc.solver_stats.get("success", False))
            statuses.append(int(PlanStatus.CONVERGED) if success else int(PlanStatus.MAX_ITERATIONS))
            plans.append(np.stack([mpc.opt_x_num["_u", d, 0].full().reshape(-1) for d in range(self.settings.horizon)]))
        options = dict(dtype=self.system.dtype, device=self.system.device)
        u = self.system.clip_input(torch.tensor(np.stack(inputs), **options))
        cost = _trajectory_cost(self.system, mean, self.system.clip_input(torch.tensor(np.stack(plans), **options)), k)
        return PlanResult(input=u, status=torch.tensor(statuses, dtype=torch.int64, device=belief.device),
                          iterations=torch.ones(batch, dtype=torch.int64, device=belief.device), expected_cost=cost)
