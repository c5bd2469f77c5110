"""The tool's main job: an object in, many diverse grasps out.

    object mesh -> 2048 surface points with normals (object-centred)
                -> CVAE samples of (C, P, D)            [cgen_tool.learn.cvae]
                -> contact solver per sample           [cgen_tool.contact.solver]
                -> the ones that hold the object best   [cgen_tool.generation.selection]
                -> Grasp objects in the object's own frame

Left hands are solved on the mirrored object and mirrored back (in the solver); an
``either`` request splits the samples between a right and a left hand. Two hands holding the
object together (:func:`generate_pairs`) need a two-hand model (32 part labels): each sample
is a right and a left grasp sharing a ``sample`` number, fitted at once by
:class:`~cgen_tool.contact.pair_solver.PairSolver` and chosen as pairs.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cgen_tool.learn.cvae import LOCKS, ContactGenCVAE
from cgen_tool.core.errors import CgenError
from cgen_tool.core.geometry import bounding_box_centre
from cgen_tool.core.forking import default_processes, forked_map
from cgen_tool.core.types import ContactMaps, Grasp, ObjectMesh
from cgen_tool.hand.model import HandModel, hands_by_side
from cgen_tool.objects.sdf import ObjectSDF
from cgen_tool.core.paths import model_dir
from cgen_tool.generation.region import MIN_REGION_POINTS, Region, region_in_scene
from cgen_tool.generation.selection import CandidatePool, ObjectDropTest, holds_region, rescore, score_holds, spread_choice
from cgen_tool.measure.metrics import M_TO_CM
from cgen_tool.contact.solver import ContactSolver, SolverPreset, load_solver_preset

DEFAULT_MODEL = "contactgen_cpu.pt"
TWO_HAND_MODEL = "contactgen_two.pt"    # the two-hand model (32 part labels)
POINTS = 2048
SIDES = ("right", "left", "either", "two")   # either: one-hand samples, sides alternating; two: pairs
# Fewer maps than this to a worker and the fork costs more than it saves: each worker pays
# the solver's fixed cost (starts, per-step overhead) again, 3-4 s on one thread.
MAPS_A_WORKER = 8
# Maps drawn per map kept for a "grasp here" region: those with the most contact inside are kept.
REGION_OVERSAMPLE = 3
# Two-hand maps drawn per pair solved: those whose hands would hold best are solved
# (pair_solver.pair_support; a map whose hands press the same way gives a pair that drops).
PAIR_OVERSAMPLE = 3
# ... and among them, the solved ones spread over where the hands touch: 0.02 of support (0 to 1)
# a cm apart. On the 14 held-out objects of bench/two_hands.py, three candidate sets, it raised the
# kept pairs' cluster size by 1.2, 2.0 and 1.0 cm; their entropy moved by +0.006, -0.005 and -0.028.
MAP_SPREAD_WEIGHT_PER_CM = 0.02
# Rounds of fresh candidates at most: while fewer than are kept hold the object along down (by the
# hold test's stand-in) or, with a region, hold it by the region, ``generate`` samples and solves
# as many again. On the eleven HELD_OUT objects of bench/hold_selection.py (20 grasps, 60
# candidates a round), three rounds against one: held in all six directions 51.8 % against 45.0 %,
# along down 80.5 % against 70.9 %, in at least three 85.0 % against 75.9 %, penetration 0.39
# against 0.35 cm³, pooled entropy 2.85 against 2.87. Four objects needed three rounds (a box, a
# ball and a puck about 10 cm across: along down 30-40 % -> 55 %), two needed two (a cone:
# 60 % -> 90 %), five one; 139 s of CPU an object against about 75.
ROUNDS = 3
# Below this largest side two hands do not fit on an object side by side (two palms are 17 cm).
MIN_TWO_HAND_SIZE_M = 0.15


@dataclass(frozen=True)
class GenerateRequest:
    samples: int = 20
    side: str = "right"
    seed: int = 0
    lock: str | None = None
    preset: str = "balanced"
    candidates: float = 3.0     # solve this many times ``samples``, keep those that hold best (1: all)
    region: str | None = None   # "grasp here": ball:X,Y,Z,R or box:X0,Y0,Z0,X1,Y1,Z1 in the asset's units and axes
    object_depth_m: float | None = None   # the solver preset's depth into the object, changed (skin on skin: less)
    hold_test: bool = False     # run the six-direction hold test on the kept grasps (scores, 2-6 s each)


def default_model_path(side: str = "right") -> Path:
    """The shipped model for ``side``: the one-hand model, or for ``two`` the two-hand one."""
    return model_dir() / (TWO_HAND_MODEL if side == "two" else DEFAULT_MODEL)


def model_record(path: Path | None = None) -> dict[str, str]:
    """A model file as outputs record it: its name and SHA-256 (never where it lies here)."""
    import hashlib

    path = Path(path) if path else default_model_path()
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise CgenError(f"{path}: cannot read the model file ({exc.strerror or exc})") from None
    return {"file": path.name, "sha256": digest}


def load_generator(path: Path | None = None) -> ContactGenCVAE:
    """The trained CVAE (default: the shipped model)."""
    from cgen_tool.learn.training import load_model

    path = Path(path) if path else default_model_path()
    if not path.exists():
        raise CgenError(f"{path}: no trained model here (train one with `cgen-tool train`)")
    return load_model(path)


def object_points(obj: ObjectMesh, seed: int, n: int = POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seeded surface samples ``[n, 3]`` and normals, and the centre they were taken about."""
    from cgen_tool.objects.loading import sample_surface

    points, normals = sample_surface(obj, n, seed)
    centre = bounding_box_centre(points)
    return points, normals, centre


def sample_maps(model: ContactGenCVAE, points: np.ndarray, normals: np.ndarray, n: int, seed: int,
                lock: str | None = None) -> list[ContactMaps]:
    """``n`` CVAE samples of the maps on object-centred points."""
    if lock not in LOCKS:
        raise CgenError(f"lock must be one of contact, contact+part (got '{lock}')")
    obj = torch.as_tensor(np.concatenate([points, normals], 1), dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    contact, part, direction, _ = model.sample(obj, n, generator=generator, lock=lock)
    return [ContactMaps(points=points, normals=normals, contact=contact[k].numpy(), part=part[k].numpy(),
                        direction=direction[k].numpy()) for k in range(n)]


def _solve_share(solve: Callable[[list[ContactMaps]], list], maps: list[ContactMaps]) -> list:
    return solve(maps)


def shared_out(solve: Callable[[list[ContactMaps]], list], maps: list[ContactMaps], processes: int | None = None
               ) -> list:
    """``solve(maps)`` with the maps shared out over forked workers (:func:`forking.forked_map`),
    at least :data:`MAPS_A_WORKER` each, the results in order. Each map is solved on its own
    (every share draws the same starts from the same seed), so the split changes nothing but
    the last bits of rounding; on tensors this small two processes of one thread beat one
    process of two (40 maps: 10.6-11.2 s against 14.9-17.5 s on 2 cores)."""
    processes = default_processes() if processes is None else processes
    workers = max(1, min(processes, len(maps) // MAPS_A_WORKER))
    shares = [[maps[i] for i in share] for share in np.array_split(np.arange(len(maps)), workers)]
    return [result for solved in forked_map(_solve_share, shares, solve, workers) for result in solved]


def solve_split(solver: ContactSolver, maps: list[ContactMaps], side: str, preset: SolverPreset | str, seed: int,
                object_sdf: ObjectSDF | None = None, processes: int | None = None) -> list[Grasp]:
    """``solver.solve(maps, side, preset, seed, object_sdf)``, :func:`shared_out`."""
    return shared_out(functools.partial(solver.solve, side=side, preset=preset, seed=seed, object_sdf=object_sdf),
                      maps, processes)


def generation_steps(request: GenerateRequest) -> int:
    """How many times :func:`generate_grasps` calls its ``on_step`` in one round: sampling, then
    solving and choosing for each side (candidates that hold too seldom, or a region, may add
    rounds of sampling and solving: :data:`ROUNDS`)."""
    return 1 + 2 * (2 if request.side == "either" else 1) + request.hold_test   # (two: sampling, solving, choosing)


def generate_grasps(obj: ObjectMesh, model: ContactGenCVAE, solver: ContactSolver, request: GenerateRequest,
                    hand_for: Callable[[str], HandModel] | None = None,
                    on_step: Callable[[str], None] | None = None) -> list[Grasp]:
    """Sample maps, solve a hand for each, and return grasps in the object's frame.
    ``hand_for`` (default: the solver's hand and its mirror) poses the candidates it keeps;
    ``on_step(what)`` is told as each step starts (:func:`generation_steps`), for progress bars."""
    on_step = on_step or (lambda what: None)
    if request.side not in SIDES:
        raise CgenError(f"side must be one of {', '.join(SIDES)} (got '{request.side}')")
    hand_for = hand_for or hands_by_side(solver.hand)
    if request.side == "two":
        grasps = generate_pairs(obj, model, solver, request, hand_for, on_step)
    else:
        grasps = generate_one_hand(obj, model, solver, request, hand_for, on_step)
    if request.hold_test:
        on_step("testing the hold in six directions")
        score_holds(obj, grasps, hand_for)
    return grasps


def generate_one_hand(obj: ObjectMesh, model: ContactGenCVAE, solver: ContactSolver, request: GenerateRequest,
                      hand_for: Callable[[str], HandModel], on_step: Callable[[str], None]) -> list[Grasp]:
    """One-hand samples (``request.side`` right, left or either) of :func:`generate_grasps`."""
    if request.samples < 1:
        raise CgenError(f"the number of samples must be at least 1 (got {request.samples})")
    if not request.candidates >= 1.0:
        raise CgenError(f"candidates must be at least 1 (times the samples; got {request.candidates})")
    points, normals, centre = object_points(obj, request.seed)
    local = points - centre
    n = max(request.samples, round(request.samples * request.candidates))
    region = None if request.region is None else region_in_scene(request.region, obj)
    alternate = ["right" if k % 2 == 0 else "left" for k in range(n)]
    sides = [request.side] * n if request.side != "either" else alternate[:n]
    wanted = [request.side] * request.samples if request.side != "either" else alternate[:request.samples]
    object_sdf = ObjectSDF(obj.vertices - centre, obj.faces)
    solver_preset = load_solver_preset(request.preset)
    if request.object_depth_m is not None:
        solver_preset = dataclasses.replace(solver_preset, object_depth_m=request.object_depth_m)
    with ObjectDropTest(obj) as drop:   # one decomposition for every round and side
        pools = {side: CandidatePool(obj, hand_for, drop) for side in sorted(set(sides))}
        # One round when every candidate is kept; otherwise rounds of fresh samples until every side
        # has as many candidates holding along down (and the region) as it keeps, at most ROUNDS.
        rounds = 1 if n == request.samples else ROUNDS
        for attempt in range(rounds):
            seed = request.seed + attempt
            on_step("sampling contact maps")
            if region is None:
                maps = sample_maps(model, local.astype(np.float32), normals.astype(np.float32), n, seed, request.lock)
            else:
                maps = maps_in_region(model, obj, local, normals, points, region, n, request, seed)
            for side, pool in pools.items():
                chosen = [m for m, s in zip(maps, sides) if s == side]
                on_step(f"solving {len(chosen)} {side} hands")
                fresh = solve_split(solver, chosen, side, solver_preset, seed, object_sdf)
                for g in fresh:  # back to the object's own frame
                    g.trans = g.trans + centre
                    g.maps.points = g.maps.points + centre
                if region is not None:
                    fresh = [g for g in fresh if holds_region(obj, g, hand_for(side), region)]
                pool.add(fresh)
            if attempt + 1 == rounds or all(pool.holding_down() >= wanted.count(side) for side, pool in pools.items()):
                break
        kept: dict[str, Iterator[Grasp]] = {}
        for side, pool in pools.items():
            if not pool.grasps and region is not None:
                raise CgenError(f"{obj.source or obj.name}: no {side} hand found that holds the object by the region "
                                f"({region.describe()}) with the thumb and two fingers; enlarge the region or "
                                f"raise --candidates")
            on_step(f"choosing the {side} grasps that hold best")
            kept[side] = iter(pool.keep(wanted.count(side)))
    in_order = (next(kept[side], None) for side in wanted)   # 'either': right and left alternate again
    return [g for g in in_order if g is not None]


def check_two_hand_object(obj: ObjectMesh) -> None:
    """A one-line error for an object too small for two hands, suggesting ``--side either``."""
    size = float(np.ptp(np.asarray(obj.vertices), axis=0).max())
    if size < MIN_TWO_HAND_SIZE_M:
        raise CgenError(f"{obj.source or obj.name}: {size * 100:.0f} cm across is too small for two hands (at "
                        f"least {MIN_TWO_HAND_SIZE_M * 100:.0f} cm); use --side either for one-hand grasps of both "
                        "sides")


def choose_pair_maps(drawn: list[ContactMaps], n: int,
                     spread_weight: float = MAP_SPREAD_WEIGHT_PER_CM) -> list[ContactMaps]:
    """The ``n`` of the ``drawn`` two-hand maps worth solving, in their drawn order: both hands
    touching (a map that gives one hand no contact has no support) and holding, their hands
    pressing against each other or carrying from below (:func:`pair_support`), and placed
    apart from the others chosen (:func:`spread_choice` over where each hand touches,
    ``spread_weight`` support a cm)."""
    from cgen_tool.contact.pair_solver import contact_centres, pair_support

    support = np.array([pair_support(m) for m in drawn])
    usable = np.flatnonzero(support > 0.0)
    if len(usable) > n:
        places = np.stack([contact_centres(drawn[i]) for i in usable]) * M_TO_CM
        usable = usable[spread_choice(-support[usable], places, n, spread_weight)]
    return [drawn[i] for i in sorted(usable)]


def generate_pairs(obj: ObjectMesh, model: ContactGenCVAE, solver: ContactSolver, request: GenerateRequest,
                   hand_for: Callable[[str], HandModel] | None = None,
                   on_step: Callable[[str], None] | None = None) -> list[Grasp]:
    """Two-hand samples: ``request.samples`` pairs, each a right and a left grasp (in that
    order) with one ``sample`` number, from a two-hand model's maps, both hands solved at
    once and the pairs that hold best with both hands static kept, spread (``request.side``
    is not read)."""
    from cgen_tool.contact.pair_solver import PAIR_PARTS, PairSolver
    from cgen_tool.generation.selection import keep_holding_pairs

    on_step = on_step or (lambda what: None)
    where = obj.source or obj.name
    if model.config.n_parts != PAIR_PARTS:
        raise CgenError(f"two-hand samples need a two-hand model ({PAIR_PARTS} part labels); this one has "
                        f"{model.config.n_parts} (one hand)")
    check_two_hand_object(obj)
    if request.region is not None:
        raise CgenError("a \"grasp here\" region is for one hand; two-hand samples take no --region")
    if request.samples < 1 or not request.candidates >= 1.0:
        raise CgenError(f"the number of samples must be at least 1 and candidates at least 1 (got "
                        f"{request.samples}, {request.candidates})")
    points, normals, centre = object_points(obj, request.seed)
    n = max(request.samples, round(request.samples * request.candidates))
    preset = load_solver_preset(request.preset)
    if request.object_depth_m is not None:
        preset = dataclasses.replace(preset, object_depth_m=request.object_depth_m)
    on_step("sampling contact maps")
    drawn = sample_maps(model, (points - centre).astype(np.float32), normals.astype(np.float32),
                        n * PAIR_OVERSAMPLE, request.seed, request.lock)
    maps = choose_pair_maps(drawn, n)
    if not maps:
        raise CgenError(f"{where}: none of the model's {n} samples puts both hands on the object; raise --candidates")
    on_step(f"solving {len(maps)} pairs of hands")
    pairs = shared_out(functools.partial(PairSolver(solver).solve, preset=preset, seed=request.seed,
                                         object_sdf=ObjectSDF(obj.vertices - centre, obj.faces)), maps)
    for pair in pairs:   # back to the object's own frame
        for g in pair:
            g.trans = g.trans + centre
            g.maps.points = g.maps.points + centre
    on_step("choosing the pairs that hold best")
    kept = keep_holding_pairs(obj, pairs, request.samples, hand_for or hands_by_side(solver.hand))
    grasps = []
    for k, (right, left) in enumerate(kept):
        right.sample = left.sample = k
        grasps += [right, left]
    return grasps


def maps_in_region(model: ContactGenCVAE, obj: ObjectMesh, local: np.ndarray, normals: np.ndarray,
                   points: np.ndarray, region: Region, n: int, request: GenerateRequest,
                   seed: int) -> list[ContactMaps]:
    """``n`` contact maps for a "grasp here" region: :data:`REGION_OVERSAMPLE` times as many
    drawn, the ``n`` with the most of their contact inside kept, and their contact outside
    cleared, so that the solver fits the hand to the region."""
    inside = region.contains(points)
    if inside.sum() < MIN_REGION_POINTS:
        raise CgenError(f"{obj.source or obj.name}: the region ({region.describe()}) holds {int(inside.sum())} of "
                        f"the object's {len(points)} surface samples; it must cover part of the object's surface")
    drawn = sample_maps(model, local.astype(np.float32), normals.astype(np.float32), n * REGION_OVERSAMPLE,
                        seed, request.lock)
    held = np.array([float(np.clip(m.contact, 0, 1)[inside].sum()) for m in drawn])
    order = [k for k in np.argsort(-held, kind="stable") if held[k] >= 1.0][:n]
    if not order:
        raise CgenError(f"{obj.source or obj.name}: the model puts no contact inside the region ({region.describe()})")
    return [ContactMaps(drawn[k].points, drawn[k].normals, np.where(inside, drawn[k].contact, 0.0), drawn[k].part,
                        drawn[k].direction) for k in sorted(order)]


def refine_grasps(obj: ObjectMesh, grasps: list[Grasp], solver: ContactSolver, preset: str = "balanced",
                  seed: int = 0, hand_for: Callable[[str], HandModel] | None = None) -> list[Grasp]:
    """Each grasp solved again from where it is (an artist's nudge, a changed finger) onto the
    contact its hand makes there, then measured as generated grasps are; in input order."""
    points, normals, _ = object_points(obj, seed)
    object_sdf = ObjectSDF(obj.vertices, obj.faces)
    hand_for = hand_for or hands_by_side(solver.hand)
    refined: dict[int, Grasp] = {}
    for side in sorted({g.side for g in grasps}):
        order = [k for k, g in enumerate(grasps) if g.side == side]
        starts = [dataclasses.replace(grasps[k], maps=solver.maps_of(grasps[k], points, normals)) for k in order]
        refined.update(zip(order, solver.refine(starts, preset, seed, object_sdf)))
    return rescore(obj, [refined[k] for k in range(len(grasps))], hand_for)


@dataclass
class Generator:
    """A model and a solver, loaded once and used for many objects: how every front end
    (``generate``, ``batch``'s workers, the demo, the Python API) generates."""

    model: ContactGenCVAE
    solver: ContactSolver
    hand_for: Callable[[str], HandModel] | None = None   # the grasps' hands (default: the solver's and its mirror)

    def __post_init__(self) -> None:
        self.hand_for = self.hand_for or hands_by_side(self.solver.hand)

    @classmethod
    def load(cls, model_path: Path | None = None, hand_for: Callable[[str], HandModel] | None = None) -> "Generator":
        """The model at ``model_path`` (default: the shipped one) and a solver for
        ``hand_for("right")`` (default: the built-in hand)."""
        hand_for = hand_for or hands_by_side(HandModel.builtin("right"))
        return cls(load_generator(model_path), ContactSolver(hand_for("right")), hand_for)

    def __call__(self, obj: ObjectMesh, request: GenerateRequest,
                 on_step: Callable[[str], None] | None = None) -> list[Grasp]:
        return generate_grasps(obj, self.model, self.solver, request, self.hand_for, on_step)
