"""The mixture of experts as a field (Sec. 3.1, Fig. 2), and the ensemble baseline.

For points x: [N, 3] and directions d: [N, 3]:

1. density filter (Sec. 3.2): points whose V_D alpha over one step is <= T get sigma = 0,
   rgb = 0 and reach neither the gate nor any expert;
2. gate (Sec. 3.3): probabilities G(x_f) over the M experts;
3. router (Sec. 3.4): the top-k experts per point, each expert evaluated on its own points
   only; outputs combined as sum_i G(x_f)_i E_i(x_f, d) (Eq. 9);
4. while training, lambda * L_rw-aux (Sec. 3.5) is reported as the ``aux`` loss.

The ensemble (``MoEConfig(ensemble=True)``, the paper's "Ens") is the limit case k = M,
G_i = 1/M: no gate, no gate FLOPs, no aux loss; all experts are finetuned jointly.

The mixture needs a step to turn V_D's density into an alpha (forward receives points, not
intervals): ``filter_step``, in world units.  :meth:`MoEField.adopt_render_settings` (the
``Field`` hook every ``render_settings_for`` calls, so the trainer and the evaluator) sets it
to the render step; before that it is half a voxel of the finest expert.

Sampling and filtering once.  The hook also sets the render step itself: ``filter.step``
names the expert whose voxel the step is counted in (``"finest"``, as the authors' code and
the single-expert baseline; ``"lowest"``; ``"source"``, V_D's expert; or an index).  And it
makes the renderer's empty-space skip *be* the filter: the renderer drops every sample whose
alpha under :meth:`skip_density` (V_D) is at or below its threshold, which the hook raises to
the filter's T at least, so a point that reaches :meth:`forward` from the renderer has
already passed V_D and forward does not evaluate V_D a second time.  A learned V_D (it needs
the gradient of its own alpha in forward) and direct calls before the hook keep the filter in
forward.

The mixture wraps the expert objects it is given (no copy): finetuning changes them.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any

import torch
from torch import Tensor, nn

from moenerf import cost
from moenerf.config import MoEConfig  # noqa: F401  (defined in the torch-free moenerf.config; importable from here)
from moenerf.fields.base import Field
from moenerf.fields.checkpoint import field_from_record, field_record
from moenerf.fields.encoding import DenseGrid
from moenerf.moe.density_filter import DensityFilter
from moenerf.moe.gate import auto_gate_hidden, auto_gate_resolution, build_gate
from moenerf.moe.losses import load_balance_loss, resolution_weights
from moenerf.moe.router import Combiner, dispatch, top_k
from moenerf.occupancy import OccupancyGrid
from moenerf.render import RenderSettings, alpha_from_density, render_image, step_from_voxels


def _voxel_count(field: Field) -> int:
    n = 1
    for s in field.resolution()["voxel_grid"]:
        n *= int(s)
    return n


# experts' boxes may differ by rounding (a box found in float32 and read back): this fraction of
# the box's largest extent
BOX_TOLERANCE = 1e-5


class MoEField(Field):
    """A sparse mixture of expert fields: itself a :class:`Field` (see the module docstring).

    experts:     fields sorted by increasing resolution (Field objects, or their checkpoint records)
    config:      :class:`MoEConfig` or a dict of its fields
    filter_step: world-unit step for the filter's alpha (default: half a voxel of the finest expert)
    restored:    skip initialising V_D and V_G from the experts (a state_dict follows: checkpoints)
    occupancies: the experts' empty-space grids (``TrainResult.occupancy``, or their state dicts;
                 None entries allowed), used once, to bake V_D: the source expert's density counts
                 as 0 where its grid is empty.  Space carved away from an expert during its training
                 was never optimised and still holds the initial density; without its grid, V_D
                 keeps that fog (harmless under a carved occupancy grid, but it filters nothing)
    """

    family = "moe"

    def __init__(
        self,
        experts: list[Field | dict[str, Any]],
        config: MoEConfig | dict | None = None,
        filter_step: float | None = None,
        restored: bool = False,
        occupancies: list | None = None,
    ) -> None:
        experts = [e if isinstance(e, Field) else field_from_record(e) for e in experts]
        if not experts:
            raise ValueError("a mixture needs at least one expert")
        boxes = torch.stack([e.aabb.detach().float().cpu() for e in experts])
        # one box for every expert and the gate (moenerf.scenebox): the gate's and the filter's grids
        # are laid over it, and an expert over another box would spend its voxels elsewhere
        spread = float((boxes - boxes[0]).abs().max())
        if spread > BOX_TOLERANCE * float((boxes[0, 1] - boxes[0, 0]).max()):
            raise ValueError(f"the experts' scene boxes differ (by up to {spread:.3g}): "
                             f"{', '.join(str([[round(v, 4) for v in c] for c in b.tolist()]) for b in boxes)}; "
                             "train every expert with the same box (the same data and box settings)")
        super().__init__(boxes[0])
        self.aabb = self.aabb.to(experts[0].aabb.device)
        counts = [_voxel_count(e) for e in experts]
        if any(b < a for a, b in zip(counts, counts[1:])):
            raise ValueError(f"experts must be sorted by increasing resolution; their voxel counts are {counts}")
        self.experts = nn.ModuleList(experts)
        for i, e in enumerate(self.experts):
            e.cost_name = f"expert{i}"
        self.num_experts = len(experts)
        cfg = MoEConfig.from_any(config)
        if restored and "straight_through" not in cfg.gate and not cfg.ensemble:
            cfg.gate["straight_through"] = False  # saved before the option existed: trained with the raw p
        if cfg.gate.get("resolution") is None:
            cfg.gate["resolution"] = auto_gate_resolution(experts[0].resolution()["voxel_grid"])
        self.config = cfg.validated(self.num_experts)
        self.k = self.config.top_k
        self.register_buffer("aux_weights", resolution_weights(self.num_experts, self.config.weights).float(), persistent=False)

        if not self.config.ensemble and self.config.gate["kind"] == "grid" and self.config.gate["hidden"] is None:
            # the gate's width follows the experts' cost (gate.max_cost_ratio of the cheapest one)
            cheapest = min(float(e.flops_per_point()["forward"]) for e in experts)
            self.config.gate["hidden"] = auto_gate_hidden(self.config.gate, self.num_experts, cheapest)
        self.gate = None if self.config.ensemble else build_gate(self.config.gate, self.num_experts)
        fspec = self.config.filter
        self.density_filter: DensityFilter | None = None
        if fspec["init"] != "none":
            source = self.experts[0] if fspec["init"] == "lowest" else self.experts[-1]
            shape = fspec["resolution"] or list(source.resolution()["voxel_grid"])
            voxel = step_from_voxels(self.aabb.cpu(), shape, 1.0)  # V_D's voxel, world units
            self.density_filter = DensityFilter(shape, fspec["threshold"], fspec["learned"], voxel_size=voxel)
        self.to(self.aabb.device)
        if occupancies is not None and len(occupancies) != len(experts):
            raise ValueError(f"occupancies: one entry per expert ({len(experts)}), got {len(occupancies)}")
        if not restored:
            self._initialise_from_experts(occupancies)

        finest = self.experts[int(torch.tensor(counts).argmax())]
        default_step = step_from_voxels(self.aabb.cpu(), finest.resolution()["voxel_grid"], 0.5)
        self.filter_step = float(filter_step) if filter_step is not None else default_step
        if not self.filter_step > 0:
            raise ValueError(f"filter_step must be positive, got {filter_step}")
        # True once the renderer's skip applies V_D (adopt_render_settings): forward then trusts it
        self._renderer_filters = False
        self.reset_routing_stats()

    @torch.no_grad()
    def _initialise_from_experts(self, occupancies: list | None) -> None:
        fspec = self.config.filter
        if self.density_filter is not None:
            index = 0 if fspec["init"] == "lowest" else self.num_experts - 1
            source = self.experts[index]
            grid = occupancies[index] if occupancies is not None else None
            if isinstance(grid, dict):
                grid = OccupancyGrid.from_state_dict(grid)

            def density(x: Tensor) -> Tensor:
                sigma = source.density(x)
                return sigma if grid is None else torch.where(grid.query(x), sigma, torch.zeros_like(sigma))

            was_training = source.training
            source.eval()
            self.density_filter.bake(density, self.aabb)
            source.train(was_training)
        if self.gate is not None and self.config.gate["init"] == "expert":
            lowest = self.experts[0]
            grid = getattr(lowest, "feature_grid", None)
            if not isinstance(grid, DenseGrid):
                raise ValueError(f"gate init 'expert' needs a dense lowest expert with a feature_grid, got {lowest.family!r}")
            if not torch.allclose(lowest.aabb, self.aabb):
                raise ValueError("gate init 'expert' needs the lowest expert's box to be the mixture's box")
            self.gate.init_from_grid(grid)

    # ---- configuration -------------------------------------------------------------------------
    def set_filter_step(self, step: float) -> None:
        """The world-unit step the filter's alpha is computed for (the render step)."""
        if not float(step) > 0:
            raise ValueError(f"filter_step must be positive, got {step}")
        self.filter_step = float(step)

    def step_expert(self) -> int:
        """Index of the expert whose voxel the sampling step is counted in (``filter.step``)."""
        choice = self.config.filter["step"]
        if choice == "finest":
            return max(range(self.num_experts), key=lambda i: _voxel_count(self.experts[i]))
        if choice == "lowest":
            return 0
        if choice == "source":
            return 0 if self.config.filter["init"] != "highest" else self.num_experts - 1
        index = int(choice)
        if not 0 <= index < self.num_experts:
            raise ValueError(f"filter.step: expert index {index} out of range for {self.num_experts} experts")
        return index

    def adopt_render_settings(self, settings: RenderSettings) -> RenderSettings:
        """The render step in voxels of :meth:`step_expert` (the ratio the caller chose, applied to
        that expert's voxel instead of the finest one's), the filter's alpha for that step, and
        the renderer's skip threshold raised to the filter's T, so that the skip is the filter
        (module docstring: V_D runs once per sample)."""
        finest = self.experts[max(range(self.num_experts), key=lambda i: _voxel_count(self.experts[i]))]
        chosen = self.experts[self.step_expert()]
        box = self.aabb.cpu()
        scale = step_from_voxels(box, chosen.resolution()["voxel_grid"], 1.0) / step_from_voxels(box, finest.resolution()["voxel_grid"], 1.0)
        out = replace(settings, step_size=settings.step_size * scale)
        self.set_filter_step(out.step_size)
        flt = self.density_filter
        if flt is not None and not flt.learned:
            out.skip_threshold = max(out.skip_threshold, flt.threshold)
            self._renderer_filters = out.skip_threshold > 0
        return out

    def init_kwargs(self) -> dict[str, Any]:
        return {
            "experts": [field_record(e, with_state=False) for e in self.experts],  # the state is the mixture's
            "config": asdict(self.config),
            "filter_step": self.filter_step,
            "restored": True,
        }

    # ---- the routed evaluation -------------------------------------------------------------------
    def _route(self, x: Tensor, d: Tensor | None, with_rgb: bool, want_probs: bool = False, prefiltered: bool = False):
        """(rgb [N,3] or None, sigma [N], G(x) [N,M] or None, points per expert, points kept).

        Filtered points get zeros everywhere; G(x) only with ``want_probs``.  ``prefiltered``:
        the points have passed V_D already (the renderer's skip), so it is not evaluated again."""
        n, m, dtype = x.shape[0], self.num_experts, x.dtype
        xn = self.normalize(x)
        training = self.training and torch.is_grad_enabled()

        # Sec. 3.2: drop empty space before the gate.
        kept: Tensor | None = None  # None: every point survives (no index copies at all)
        alpha_d = None
        if self.density_filter is not None and not prefiltered:
            learn = training and self.density_filter.learned
            with torch.set_grad_enabled(learn):
                alpha_d = self.density_filter.alpha(xn, self.filter_step)
            kept_idx = (alpha_d.detach() > self.density_filter.threshold).nonzero().squeeze(1)
            if kept_idx.numel() < n:
                kept = kept_idx
        # index_select throughout, not x[kept]: several times faster on the CPU, the same rows
        xf = xn if kept is None else xn.index_select(0, kept)
        num_kept = xf.shape[0]

        # Sec. 3.3 / 3.4: probabilities, top-k, dispatch.
        probs = None
        if self.gate is None:  # ensemble
            values = torch.full((num_kept, m), 1.0 / m, dtype=dtype, device=x.device)
            indices = torch.arange(m, device=x.device).expand(num_kept, m)
        else:
            df = None
            if self.gate.use_dirs:
                df = d if d is not None else torch.zeros_like(x)  # density(x) has no view: route as for d = 0
                df = df if kept is None else df.index_select(0, kept)
            probs = self.gate(xf, df)
            # renormalised only for k > 1, as the authors do: a k = 1 weight of 1 would cut the gate
            # off from the photometric loss
            values, indices = top_k(probs, self.k, self.config.renormalize and self.k > 1)
            st = self.config.gate["straight_through"]
            if st is True or (st == "top1" and self.k == 1):
                # forward: the renormalised weights (1 for k = 1); backward: the raw probabilities'
                value = values / values.sum(dim=-1, keepdim=True).clamp(min=torch.finfo(values.dtype).tiny)
                values = value.detach() + (values - values.detach())
        routed = dispatch(values, indices, m)

        combiner = Combiner(n, self.config.combine, self.filter_step, dtype, x.device, with_rgb)
        for i, expert in enumerate(self.experts):
            if routed.counts[i] == 0:
                continue  # an expert without points costs nothing
            local, weight = routed.expert(i)
            index = local if kept is None else (kept if local is None else kept.index_select(0, local))
            xi = x if index is None else x.index_select(0, index)
            if with_rgb:
                di = d if index is None else d.index_select(0, index)
                rgb_i, sigma_i = expert(xi, di)
                combiner.add(index, weight, sigma_i, rgb_i)
            else:
                combiner.add(index, weight, expert.density(xi))
        sigma = combiner.sigma()

        if training:
            self._report_training_losses(probs, routed.counts, num_kept, alpha_d, kept, sigma)
        full_probs = None
        if want_probs:
            full_probs = torch.zeros(n, m, dtype=values.dtype, device=x.device)
            p = probs if probs is not None else values
            full_probs = full_probs.index_copy(0, kept, p) if kept is not None else p
        return combiner.rgb, sigma, full_probs, routed.counts, num_kept

    def _report_training_losses(self, probs, counts, num_kept, alpha_d, kept, sigma) -> None:
        if probs is not None and self.config.lambda_aux > 0:
            aux = load_balance_loss(probs, counts, self.aux_weights, self.config.normalizer, self.k)
            self.report_loss("aux", self.config.lambda_aux * aux)
        if alpha_d is not None and self.density_filter.learned and num_kept > 0:
            # Distil V_D towards the mixture on the points it let through.
            a_d = alpha_d if kept is None else alpha_d.index_select(0, kept)
            s = sigma.detach() if kept is None else sigma.detach().index_select(0, kept)
            a_mix = alpha_from_density(s, torch.full_like(s, self.filter_step))
            w = self.config.filter["distill_weight"]
            self.report_loss("filter", w * torch.mean((a_d - a_mix.to(a_d.dtype)) ** 2))

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        prefiltered = self._renderer_filters
        rgb, sigma, _, counts, num_kept = self._route(x, d, with_rgb=True, prefiltered=prefiltered)
        if prefiltered:  # the filter's own counts were recorded when skip_density ran
            self._record_routing(0, 0, counts)
        else:
            self._record_routing(x.shape[0], num_kept, counts)
        return rgb, sigma

    def gate_and_density(self, x: Tensor, d: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(sigma [N], G(x) [N, M]) from density-only expert passes; G = 0 for filtered points
        and 1/M everywhere for the ensemble (what the Fig. 5 pictures render)."""
        _, sigma, probs, _, _ = self._route(x, d, with_rgb=False, want_probs=True)
        return sigma, probs

    def density(self, x: Tensor) -> Tensor:
        """The mixture's density: filter, gate and the routed experts' density-only passes."""
        return self._route(x, None, with_rgb=False)[1]

    def skip_density(self, x: Tensor) -> Tensor:
        """V_D's density (what the renderer and occupancy grid skip empty space with)."""
        if self.density_filter is None:
            return self.density(x)
        sigma = self.density_filter.density(self.normalize(x))
        if self._renderer_filters:  # this is the filter pass: count what it keeps
            alpha = alpha_from_density(sigma, torch.full_like(sigma, self.filter_step))
            kept = int((alpha > self.density_filter.threshold).sum())
            self._routing["points"] += x.shape[0]
            self._routing["kept"] += kept
            if x.shape[0]:
                self.report_stat("moe/filtered_fraction", 1.0 - kept / x.shape[0])
        return sigma

    # ---- routing statistics ----------------------------------------------------------------------
    def reset_routing_stats(self) -> None:
        self._routing = {"points": 0, "kept": 0, "counts": [0] * self.num_experts}

    def _record_routing(self, n: int, num_kept: int, counts: list[int]) -> None:
        r = self._routing
        r["points"] += n
        r["kept"] += num_kept
        r["counts"] = [a + b for a, b in zip(r["counts"], counts)]
        if n:
            self.report_stat("moe/filtered_fraction", 1.0 - num_kept / n)
        total = sum(counts)
        for i, c in enumerate(counts):
            self.report_stat(f"moe/share_expert{i}", c / total if total else 0.0)

    def routing_stats(self) -> dict[str, Any]:
        """Accumulated since the last :meth:`reset_routing_stats`: points given to the filter,
        points past it (counted where V_D ran: in forward, or in the renderer's skip once the
        render settings are adopted), (point, expert) evaluations per expert and their shares
        (shares sum to 1; with top-k each kept point counts k times)."""
        r = self._routing
        total = sum(r["counts"])
        return {
            "points": r["points"],
            "points_kept": r["kept"],
            "filtered_fraction": 1.0 - r["kept"] / r["points"] if r["points"] else 0.0,
            "evaluations_per_expert": list(r["counts"]),
            "share_per_expert": [c / total if total else 0.0 for c in r["counts"]],
            "top_k": self.k,
        }

    # ---- the evaluator's hooks -------------------------------------------------------------------
    def begin_evaluation(self) -> None:
        self.reset_routing_stats()
        self._evaluation_reads = None

    def evaluation_observer(self):
        """Records the grid entries the evaluator's renders read (:class:`~moenerf.moe.prune.ReadRecorder`),
        so that :meth:`extra_results` prunes without rendering the views once more to find them."""
        from moenerf.moe.prune import ReadRecorder

        if getattr(self, "_evaluation_reads", None) is None:
            self._evaluation_reads = ReadRecorder(self)
        return self._evaluation_reads

    def extra_results(self, rays, settings, occupancy, chunk: int, views=None) -> dict[str, Any]:
        """Routing over the evaluated views, and ||w||_0 after pruning the grid entries no routed
        point of those rays reads (on a copy: pruning is in place).  The reads are what the
        evaluator's renders under :meth:`evaluation_observer` recorded, every view of them.
        ``views``: some of those renders (origins, dirs, render_image output), the evaluator's
        spot check (``EvalConfig.check_views``): the pruned copy must render each identically,
        else pruning is undone (``verified``: False; None when ``views`` is empty)."""
        import copy

        from moenerf.moe.prune import prune_recorded, prune_unread

        routing = self.routing_stats()
        recorder = getattr(self, "_evaluation_reads", None)
        self._evaluation_reads = None  # not copied along, not kept past this evaluation
        twin = copy.deepcopy(self)
        if views is not None and recorder is not None and recorder.used:
            reads = recorder.moved_to(twin)

            def render_again():
                return [render_image(twin, o, d, settings, occupancy, chunk) for o, d, _ in views]

            pruned = prune_recorded(twin, reads, [out for _, _, out in views], render_again if views else None,
                                    rays[0].shape[0])
        else:
            pruned = prune_unread(twin, rays, settings, occupancy=occupancy, chunk=chunk)
        shares = {f"expert{i}": s for i, s in enumerate(routing["share_per_expert"])}
        return {"moe": {"routing": routing, "pruning": pruned},
                "metrics": {"nonzero_parameters_reachable": pruned["nonzero_after"], "point_shares": shares}}

    # ---- accounting ------------------------------------------------------------------------------
    def resolution(self) -> dict[str, Any]:
        per = [e.resolution() for e in self.experts]
        finest = max(range(len(per)), key=lambda i: _voxel_count(self.experts[i]))
        return {
            "voxel_grid": list(per[finest]["voxel_grid"]),
            "experts": per,
            "gate": self.gate.describe() if self.gate is not None else None,
            "filter": list(self.density_filter.shape) if self.density_filter is not None else None,
            "top_k": self.k,
            "ensemble": self.config.ensemble,
        }

    def flops_per_point(self) -> dict[str, float]:
        """Nominal: filter + gate + k/M of the experts' summed cost (balanced routing).  What
        a render really costs is what the experts, gate and filter record in a FlopMeter."""
        share = self.k / self.num_experts
        filt = float(cost.trilinear_flops(1)) if self.density_filter is not None else 0.0
        gate = self.gate.flops_per_point() if self.gate is not None else 0.0
        per = [e.flops_per_point() for e in self.experts]
        return {
            "forward": filt + gate + share * sum(p["forward"] for p in per),
            "density": filt + gate + share * sum(p["density"] for p in per),
        }

    def param_groups(self) -> list[dict[str, Any]]:
        groups = []
        for i, e in enumerate(self.experts):
            for g in e.param_groups():
                groups.append({**g, "name": f"expert{i}/{g['name']}", "params": list(g["params"])})
        if self.gate is not None:
            groups += self.gate.param_groups(self.config.gate["lr_grid"], self.config.gate["lr_mlp"])
        if self.density_filter is not None:
            groups += self.density_filter.param_groups(self.config.filter["lr"])
        return [g for g in groups if g["params"]]

    def regularization(self) -> dict[str, Tensor]:
        if not self.config.expert_regularization:
            return {}
        return {f"expert{i}/{k}": v for i, e in enumerate(self.experts) for k, v in e.regularization().items()}

    def update_schedule(self, step: int) -> bool:
        """The experts' own schedules (upsampling) are not replayed during the joint finetune."""
        return False

    def counted_tensors(self) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        for i, e in enumerate(self.experts):
            out.update({f"expert{i}.{k}": v for k, v in e.counted_tensors().items()})
        if self.gate is not None:
            out.update({f"gate.{k}": v for k, v in self.gate.named_parameters()})
        if self.density_filter is not None:
            out["filter.grid"] = self.density_filter.grid.grid  # a copy, so it counts on its own
        return out

    def extra_images(self, render_view) -> dict[str, Tensor]:
        from moenerf.moe.visualize import gate_pictures

        return gate_pictures(self, render_view)


def build_moe(
    experts: list[Field],
    cfg: MoEConfig | dict | None = None,
    filter_step: float | None = None,
    occupancies: list | None = None,
) -> MoEField:
    """The mixture of ``experts`` (sorted by increasing resolution) under ``cfg``; ``occupancies``:
    the experts' trained empty-space grids (see :class:`MoEField`), strongly recommended."""
    return MoEField(list(experts), cfg, filter_step=filter_step, occupancies=occupancies)
