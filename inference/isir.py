r"""Samples of a grasp posterior by GeodesicHMC with global moves (iterated SIR).

The targets :math:`\pi(h) \propto p_0(h \mid P)\, R(h)`, :math:`R = \prod_k \hat r_k`, have
several modes (objects, sides of an object, the two finger orders), and local HMC moves do not
cross between them: chains stay where they started, and their R-hat stays far above 1 however
long they run. One move that crosses anywhere is *iterated sampling-importance-resampling*
(i-SIR; Andrieu, Doucet & Holenstein 2010, Andrieu, Lee & Vihola 2018) with an independent
proposal :math:`g`: for each chain at :math:`h`, draw :math:`K-1` fresh candidates from
:math:`g`, and pick the next state among the :math:`K` points (the current one included) with
probability proportional to :math:`w = \tilde\pi / g`, :math:`\tilde\pi` the unnormalised
target. For any fixed :math:`g` that is positive wherever :math:`\pi` is, this kernel leaves
:math:`\pi` invariant, so alternating it with GeodesicHMC transitions (which refine locally)
keeps every chain exact; the chains mix across modes at a rate set by :math:`K` times the
relative effective sample size of :math:`w` under :math:`g`. Two proposals:

``"prior"``
    :math:`g = p_0`, drawn exactly by rejection sampling; the weights are :math:`w = R` (the
    unknown normaliser of :math:`p_0` cancels). Peaked ratios (later rounds) leave an ESS of
    2-3 among 64 candidates, so few moves are accepted.
``"mixture"`` (:class:`MixtureProposal`, built by :func:`fit_mixture` before the chains run)
    .. math::
        g(x, q) = \alpha\, d(x, q) + (1 - \alpha) \sum_j w_j\,
            \mathcal N(x; x_j, \operatorname{diag} s^2)\, A_\kappa(q; q_j),

    a kernel mixture around weighted points of :math:`\pi` and a *defensive* component
    :math:`d` with a known normalised density (:class:`GridDefensive`: the occupancy grid
    proposal of :class:`~models.priors.GridProposal` times the uniform orientation), which
    bounds :math:`w \le \tilde\pi / (\alpha d)`. On :math:`S^3` the kernel is the antipodal von
    Mises–Fisher mixture :math:`A_\kappa(q; \mu) = C_4(\kappa) \cosh(\kappa\, \mu^\top q)`
    (q and −q are one rotation); on :math:`S^1` (the 4-DoF yaw) a plain von Mises–Fisher. The
    points and weights come from adaptive importance sampling: exact :math:`p_0` draws
    weighted by :math:`R` give :math:`g_1`; draws of :math:`g_s` weighted by
    :math:`\tilde\pi / g_s` (one scale for every stage, each :math:`g_s` being normalised)
    give the next. Everything is drawn before, and independently of, the chains, so
    the i-SIR kernel is exact for the resulting :math:`g`; :math:`g > 0` everywhere (Gaussian
    and von Mises–Fisher kernels), and the weights of candidates and of the current state
    come from one formula, :math:`\log \tilde\pi - \log g` with :math:`\tilde\pi` the
    posterior's ``log_density`` (p_0's density up to its constant, times :math:`R`). On p_2 of
    the shipped 6-DoF model its relative ESS is 3-15 % (p_0's: 0.3 %), and with K = 64 the
    moves change the state in ~90 % of moves instead of ~20 % (BENCHMARKS.md).

Every chain gets its own candidates, so the chains stay independent (R-hat assumes it). The
candidates do not depend on the chains' states, so those of many moves are drawn, and their
weights evaluated, in one batch (up to :data:`CANDIDATE_BATCH` points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from inference.hmc import GeodesicHMC
from models.sphere import VonMisesFisher, log_bessel_iv

__all__ = ["sample_with_global_moves", "CANDIDATE_BATCH", "MixtureProposal", "GridDefensive",
           "fit_mixture", "PROPOSALS"]

#: The most candidates drawn (and scored) in one batch.
CANDIDATE_BATCH = 32768
#: The global proposals :func:`sample_with_global_moves` builds by name.
PROPOSALS = ("prior", "mixture")
#: Rows of candidates scored against the mixture's components at once.
_DENSITY_CHUNK = 4096


def _log_ratio(post, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return post.log_ratio(post.module.to_grasp(x, q)).double()


def _log_target(post, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``log π̃`` at site values: the posterior's log joint (p_0 up to a constant, times R)."""
    with torch.no_grad():
        return post.log_density({"x": x, "q": q}).double()


def _uniform_sphere_log_area(dim: int) -> float:
    """``log |S^{dim-1}|``: 2π for the circle, 2π² for S³."""
    return math.log(2.0) + dim / 2 * math.log(math.pi) - math.lgamma(dim / 2)


class GridDefensive:
    """d(x, q) = grid(x) · U(q): an occupancy grid proposal times the uniform orientation.

    Both factors are normalised densities (positions w.r.t. Lebesgue measure on the workspace,
    orientations w.r.t. the surface measure of S^{dim-1}), and both have exact samplers: a
    cell of the grid by its probability, then a uniform point in it. Kept on the CPU, where the
    mixture lives, whatever the posterior's device.

    Args:
        grid: a :class:`~models.priors.GridProposal` (``post.grid_proposal()``).
        dim: 4 for quaternions, 2 for the 4-DoF yaw vector.
    """

    def __init__(self, grid, dim: int) -> None:
        self.dim = int(dim)
        self.resolution, self.cell, self.workspace = grid.resolution, grid.cell, grid.workspace
        self.probs = grid.probs.detach().double().cpu()
        self._log_cell = torch.log(self.probs) - 3 * math.log(self.cell)
        self._log_u = -_uniform_sphere_log_area(self.dim)

    def sample(self, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        r = self.resolution
        cells = torch.multinomial(self.probs, n, replacement=True, generator=gen)
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], -1)
        u = torch.rand(n, 3, generator=gen, dtype=torch.float64)
        x = ((ijk + u) * self.cell).clamp(0.0, self.workspace.size * (1 - 1e-7))
        q = torch.randn(n, self.dim, generator=gen, dtype=torch.float64)
        return {"x": x, "q": q / q.norm(dim=-1, keepdim=True)}

    def log_prob(self, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        r = self.resolution
        x = x.double()
        ijk = torch.floor(x / self.cell).long().clamp(0, r - 1)
        lp = self._log_cell[(ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]]
        inside = self.workspace.contains(x)
        return torch.where(inside, lp, torch.full_like(lp, -math.inf)) + self._log_u


@dataclass
class MixtureProposal:
    r"""A fixed kernel-mixture proposal on R³ × S^{D-1} with a defensive component.

    ``g = α d + (1 − α) Σ_j w_j N(x; x_j, diag s²) A_κ(q; q_j)``, module docstring.

    Attributes:
        x: ``(J, 3)`` component centres (positions).
        q: ``(J, D)`` component centres (unit vectors).
        log_w: ``(J,)`` log component weights (normalised).
        scale: ``(3,)`` or ``(J, 3)`` the Gaussian kernels' standard deviations (shared, or
            per component).
        kappa: the orientation kernels' concentration.
        defensive: an object with ``sample(n, gen)`` and normalised ``log_prob(x, q)``.
        alpha: the defensive component's weight, in (0, 1].
        antipodal: whether the orientation kernel is symmetric under q → −q.
    """

    x: torch.Tensor
    q: torch.Tensor
    log_w: torch.Tensor
    scale: torch.Tensor
    kappa: float
    defensive: Any
    alpha: float = 0.1
    antipodal: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not self.kappa > 0:
            raise ValueError(f"kappa must be positive, got {self.kappa}")
        self.x = self.x.double()
        self.q = self.q.double() / self.q.double().norm(dim=-1, keepdim=True)
        self.log_w = torch.log_softmax(self.log_w.double(), 0)
        self.scale = self.scale.double()
        if not bool((self.scale > 0).all()):
            raise ValueError("the position kernels' scales must be positive")
        d = self.q.shape[-1]
        nu = d / 2 - 1
        k = torch.tensor(float(self.kappa), dtype=torch.float64)
        self._log_c = float(nu * torch.log(k) - (nu + 1) * math.log(2 * math.pi)
                            - log_bessel_iv(nu, k))
        self.scale = self.scale.expand_as(self.x)
        self._log_gauss = -torch.log(self.scale).sum(-1) - 1.5 * math.log(2 * math.pi)

    @property
    def components(self) -> int:
        return len(self.log_w)

    def sample(self, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        """``n`` exact draws ``{"x": (n, 3), "q": (n, D)}`` (float32, on the CPU)."""
        defend = torch.rand(n, generator=gen, dtype=torch.float64) < self.alpha
        j = torch.multinomial(self.log_w.exp(), n, replacement=True, generator=gen)
        x = self.x[j] + self.scale[j] * torch.randn(n, 3, generator=gen, dtype=torch.float64)
        seed = int(torch.randint(0, 2**62, (1,), generator=gen))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            kappa = torch.tensor(float(self.kappa), dtype=torch.float64)
            q = VonMisesFisher(self.q[j], kappa, validate_args=False).sample()
        if self.antipodal:
            sign = torch.randint(0, 2, (n, 1), generator=gen, dtype=torch.float64) * 2 - 1
            q = q * sign
        q = q / q.norm(dim=-1, keepdim=True)
        nd = int(defend.sum())
        if nd:
            d = self.defensive.sample(nd, gen)
            x[defend] = d["x"].double()
            q[defend] = d["q"].double()
        return {"x": x.float(), "q": q.float()}

    def log_prob(self, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``log g`` at ``x (N, 3)``, ``q (N, D)`` → ``(N,)`` (float64)."""
        x, q = x.double(), q.double()
        # Σ_d (x_d − c_jd)² / s_jd², expanded into matrix products (no (N, J, 3) tensor)
        inv = self.scale.reciprocal() ** 2  # (J, 3)
        lin = self.x * inv
        const = (self.x * lin).sum(-1)
        out = []
        for i in range(0, len(x), _DENSITY_CHUNK):
            xi, qi = x[i:i + _DENSITY_CHUNK], q[i:i + _DENSITY_CHUNK]
            d2 = ((xi * xi) @ inv.T - 2 * xi @ lin.T + const).clamp_min(0.0)
            lx = -0.5 * d2 + self._log_gauss
            t = self.kappa * (qi @ self.q.T)
            lq = (torch.logaddexp(t, -t) - math.log(2.0) if self.antipodal else t) + self._log_c
            out.append(torch.logsumexp(self.log_w + lx + lq, 1))
        mix = torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)
        lw = math.log1p(-self.alpha) if self.alpha < 1 else -math.inf
        return torch.logaddexp(mix + lw, self.defensive.log_prob(x, q) + math.log(self.alpha))


def _weighted_components(x, q, log_w, components: int, gen):
    """Resample ``components`` centres by weight (multinomial); duplicates add their weights."""
    w = torch.softmax(log_w.double(), 0)
    idx = torch.multinomial(w, components, replacement=True, generator=gen)
    uniq, counts = torch.unique(idx, return_counts=True)
    return x[uniq], q[uniq], torch.log(counts.double())


def _bandwidth(x, log_w, factor: float, centres=None, neighbours: int = 0,
               local: float = 0.5) -> torch.Tensor:
    """Kernel scales: ``factor`` × the weighted sd × ESS^(-1/(d+4)), d = 6 (Scott), per axis.

    With ``neighbours`` k > 0 each component's scale is capped at ``local`` × the distance from
    its centre to the k-th nearest other centre, so narrow modes far apart get narrow kernels
    (a global sd spans the distances between modes). Returns ``(3,)`` or ``(J, 3)``.
    """
    w = torch.softmax(log_w.double(), 0)
    mean = (w[:, None] * x.double()).sum(0)
    sd = ((w[:, None] * (x.double() - mean) ** 2).sum(0)).sqrt()
    ess = float(1.0 / (w * w).sum())
    scale = (factor * sd * ess ** (-1 / 10)).clamp_min(1e-4)
    if neighbours < 1 or centres is None or len(centres) < 2:
        return scale
    c = centres.double()
    d = torch.cdist(c, c)
    k = min(neighbours, len(c) - 1)
    dk = torch.kthvalue(d, k + 1, dim=1).values  # the 0th is the centre itself
    return torch.minimum(scale[None], (local * dk)[:, None]).clamp_min(1e-4)


def fit_mixture(post, *, pool: int = 8192, stages: int = 3, components: int = 512,
                bandwidth: float = 0.5, kappa: float = 16.0, alpha: float = 0.1,
                neighbours: int = 0, local: float = 0.5, defensive=None,
                seed: int = 0) -> tuple[MixtureProposal, dict[str, float]]:
    """A :class:`MixtureProposal` for ``post``'s target by adaptive importance sampling.

    Stage 1 weights ``pool`` exact p_0 draws by R; each later stage draws ``pool`` points
    from the previous mixture and weights them by ``π̃ / g``. Each stage's mixture has
    ``components`` centres resampled by weight from the weighted points of the stages after
    the first (their weights share a scale: every g is normalised), or from the first
    stage's alone.

    Args:
        post: a :class:`~inference.posterior.GraspPosterior` (``sample_prior``, ``log_ratio``,
            ``log_density``, ``grid_proposal``) or an object with the same methods.
        pool: points drawn and weighted per stage.
        stages: importance-sampling stages (1: the p_0 stage only).
        components: centres resampled per stage.
        bandwidth: the Gaussian kernels' scale factor (:func:`_bandwidth`).
        neighbours, local: cap each kernel's scale at ``local`` × the distance to the
            ``neighbours``-th nearest other centre (0: one scale for all components).
        kappa: the orientation kernels' concentration.
        alpha: the defensive component's weight.
        defensive: the defensive component (default :class:`GridDefensive` of
            ``post.grid_proposal()`` and the uniform orientation).
        seed: seeds every draw.

    Returns:
        ``(proposal, info)``, ``info["stage_ess"]``: the relative ESS of the last stage's
        weights (1 when the proposal equals the target).
    """
    if stages < 1 or pool < 2 or components < 1:
        raise ValueError(f"need stages >= 1, pool >= 2, components >= 1; got {stages}, {pool}, "
                         f"{components}")
    gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    s = post.sample_prior(pool, seed=int(seed) * 7919 + 3)
    lw = _log_ratio(post, s["x"], s["q"])
    dim = s["q"].shape[-1]
    device = s["x"].device
    if defensive is None:
        defensive = GridDefensive(post.grid_proposal(), dim)
    info: dict[str, float] = {}
    g = None
    kept: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    for stage in range(stages):
        if stage > 0:  # π̃/g with g normalised: the stages' weights share one scale
            kept.append((s["x"].cpu(), s["q"].cpu(), lw.cpu()))
            sx, sq, lw_all = (torch.cat(v) for v in zip(*kept, strict=True))
        else:
            sx, sq, lw_all = s["x"].cpu(), s["q"].cpu(), lw.cpu()
        cx, cq, clw = _weighted_components(sx, sq, lw_all, components, gen)
        scale = _bandwidth(sx, lw_all, bandwidth, cx, neighbours, local)
        g = MixtureProposal(cx, cq, clw, scale, kappa, defensive, alpha=alpha,
                            antipodal=dim == 4)
        if stage + 1 < stages:
            s = {k: v.to(device) for k, v in g.sample(pool, gen).items()}
            lw = _weights(post, g, s["x"], s["q"])
            w = torch.softmax(lw, 0)
            info["stage_ess"] = float(1.0 / (w * w).sum()) / pool
    info["components"] = g.components
    return g, info


def _weights(post, proposal, x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Log i-SIR weights ``log π̃ − log g`` (``proposal`` None: ``log R``, g = p_0)."""
    if proposal is None:
        return _log_ratio(post, x, q)
    lt = _log_target(post, x, q)
    lw = lt - proposal.log_prob(x.cpu(), q.cpu()).to(lt.device)
    return torch.nan_to_num(lw, nan=-math.inf)


def sample_with_global_moves(post, num_samples: int, *, num_chains: int, warmup_steps: int,
                             num_steps: int, candidates: int, seed: int,
                             step_size: float = 0.05,
                             proposal: str | MixtureProposal = "mixture",
                             mixture: dict | None = None) -> tuple[dict, dict[str, Any]]:
    """GeodesicHMC transitions of ``post``'s target, each followed by an i-SIR move.

    Args:
        post: a :class:`~inference.posterior.GraspPosterior` with at least one ratio.
        num_samples: draws per chain after warm-up.
        num_chains: chains run together.
        warmup_steps: GeodesicHMC warm-up transitions (the global moves run during warm-up
            too, so chains reach their modes early).
        num_steps: leapfrog steps per transition.
        candidates: ``K``, the points among which each global move chooses (``K - 1`` fresh
            draws of the proposal per chain and move); ``1`` turns the moves off.
        seed: seeds the chains' starts, the kernel, the proposal, the candidates and the
            choices.
        step_size: the initial step size.
        proposal: ``"mixture"`` (:func:`fit_mixture`, built here before the chains run;
            the default, BENCHMARKS.md "R-hat of the p_t chains"), ``"prior"`` (exact p_0
            draws) or a prebuilt :class:`MixtureProposal`.
        mixture: keyword arguments of :func:`fit_mixture` for ``proposal="mixture"``.

    Returns:
        ``(grouped, info)``: name → ``(num_chains, num_samples, *shape)`` site values, and
        ``{"kernel", "warmup", "init", "moved", "proposal"}`` (``moved``: fraction of global
        moves after warm-up that changed the state; ``proposal``: the mixture's fit record,
        empty for p_0) for :func:`~inference.health.sampler_health`.
    """
    if not post.ratios:
        raise ValueError("the posterior has no ratio: its target p_0 has an exact sampler")
    if candidates < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates}")
    fit: dict[str, float] = {}
    if isinstance(proposal, str):
        if proposal not in PROPOSALS:
            raise ValueError(f"proposal must be one of {PROPOSALS} or a MixtureProposal, "
                             f"got {proposal!r}")
        if proposal == "mixture" and candidates > 1:
            proposal, fit = fit_mixture(post, seed=seed, **(mixture or {}))
        else:
            proposal = None
    elif not isinstance(proposal, MixtureProposal):
        raise TypeError(f"proposal must be a name or a MixtureProposal, got {type(proposal)}")
    init = post.initial_points(num_chains, 32 * num_chains, seed)
    kernel = GeodesicHMC(post.conditioned_model(), step_size=step_size, num_steps=num_steps,
                         num_chains=num_chains, init_params=init, seed=seed)
    kernel.setup(warmup_steps)
    params = dict(kernel.initial_params)
    gen = torch.Generator().manual_seed(int(seed) + 1)
    cand_gen = torch.Generator().manual_seed(int(seed) * 1009 + 7)
    to_u = kernel.transforms
    device = getattr(post, "device", torch.device("cpu"))
    kept: dict[str, list[torch.Tensor]] = {"x": [], "q": []}
    moved, moves = 0, 0
    c = num_chains
    total = warmup_steps + num_samples
    per_move = c * (candidates - 1)
    block = max(1, CANDIDATE_BATCH // max(per_move, 1))
    for i in range(total):
        params = kernel.sample(params)
        if candidates > 1:
            if i % block == 0:  # the candidates of the next `block` moves, drawn together
                nb = min(block, total - i)
                if proposal is None:
                    pool = post.sample_prior(nb * per_move, seed=int(seed) * 1009 + i + 7)
                else:
                    pool = {k: v.to(device) for k, v in
                            proposal.sample(nb * per_move, cand_gen).items()}
                pool_lw = _weights(post, proposal, pool["x"], pool["q"])
                if "x" in to_u:  # a point on the support's boundary cannot be a state
                    inside = torch.isfinite(to_u["x"](pool["x"])).all(-1)
                    pool_lw = torch.where(inside, pool_lw, -math.inf)
            j = (i % block) * per_move
            fresh = {k: v[j:j + per_move] for k, v in pool.items()}
            cur = kernel.constrain(params)
            lw_cur = _weights(post, proposal, cur["x"].detach(), cur["q"].detach())
            lw_new = pool_lw[j:j + per_move].reshape(c, candidates - 1)
            lw = torch.cat([lw_cur[:, None], lw_new], 1)
            u = torch.rand(lw.shape, generator=gen, dtype=torch.float64).clamp_min(1e-300)
            pick = torch.argmax(lw - torch.log(-torch.log(u)), 1)
            jump = pick > 0
            if bool(jump.any()):
                rows = torch.nonzero(jump).flatten()
                flat = rows * (candidates - 1) + (pick[rows] - 1)
                new = {}
                for k in ("x", "q"):
                    v = cur[k].clone()
                    v[rows] = fresh[k][flat].to(v.dtype)
                    new[k] = v
                params = {k: (to_u[k](new[k]) if k in to_u else new[k]) for k in params}
            if i >= warmup_steps:
                moved += int(jump.sum())
                moves += c
        if i >= warmup_steps:
            cur = kernel.constrain(params)
            for k in kept:
                kept[k].append(cur[k].detach())
    grouped = {k: torch.stack(v, 1) for k, v in kept.items()}
    info = {"kernel": kernel, "warmup": warmup_steps, "init": dict(post.last_init),
            "moved": moved / moves if moves else math.nan, "proposal": fit}
    return grouped, info
