"""The MCTS gait planner (paper Sec. II, Fig. 2): selection, expansion, simulation, backprop.

``plan`` is a pure, jitted function of a PRNG key and the robot's root (MPC problem and contact
timers); it can be ``jax.vmap``-ed over roots. The search repeats

- selection: from the root, descend to the child of lowest Lower Confidence Bound
  LCB = mean_child / mean_parent − c·√(ln N_parent / N_child) until reaching a node that is not
  expanded; costs are taken relative to the parent's mean, so that c means the same whatever the
  scale of the costs;
- expansion: add every child the timing rules allow (``contact.feasible_contacts``);
- simulation: score the new children with an evaluator (``mcts_jax.evaluators``: the rollouts
  of all of them one batched QP solve, a value function, or the hybrid mix of the two);
- backpropagation: add the children's costs and visits to every ancestor (visit-weighted means),

and stops when selection reaches a terminal node (depth H: converged), or at the expansion cap or
the tree's capacity (capped). The plan is the cheapest complete sequence any rollout scored
(``final_plan: best_rollout``), or the greedy path of lowest mean cost completed to the horizon by
the cheapest rollout of its last node (``greedy``).

``plan_with_budget`` runs the same search under a wall-clock budget (the control loop's 80 ms),
asking the host clock before each step, and returns the best plan found so far; it can switch to a
second evaluator for the budget's second half (the paper's hybrid planner: the value function
alone).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mcts_jax import contact, deadline, evaluators
from mcts_jax.tree import Tree, init_tree, update
from mpc_jax import condensed
from mpc_jax.mpc import MPCSetup


class Status:
    """Why a search stopped (``PlanResult.status``)."""

    RUNNING = -1
    CONVERGED = 0       # selection reached a terminal node
    CAPPED = 1          # expansion cap, tree capacity or time budget
    FAILED = 2          # the root has no feasible child, non-finite values or negative timers
    NAMES = ("converged", "capped", "failed")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static settings of the search (the ``planner`` config section).

    Attributes:
      tree_dt: duration of one tree step [s], a multiple of the MPC step.
      horizon: planning horizon [s]; depth H = horizon / tree_dt; must equal the MPC's.
      rollouts: M random completions per new node (0: value function only).
      exploration: constant c of the LCB bonus (on costs relative to the parent's).
      capacity: maximum number of nodes.
      max_expansions: expansion cap.
      timing: minimum swing/stance times and optional extra rules.
      swing_weight: λ of the swing-time cost [cost per second].
      reference_swing_time: T_sw_r [s]. The paper gives no value; 0.24 s, the minimum swing
        time, so that the term only charges swings longer than the shortest allowed one: in the
        closed loop the 0.24 s swings track best (a 0.32 s reference made every gait a slow
        0.32 s trot; see the README's planner-quality notes).
      value_mix: α of P_n = α·P̄_n + (1 − α)·P̄_vf.
      rollout_max_iter: iteration cap of the rollouts' QP solves (the slowest of a batch decide
        how long it runs; a capped rollout keeps its approximate cost and its status).
      child_buckets: sizes (in children, out of every 16 slots) the completions of an
        expansion are drawn for (under ``vmap`` every bucket runs, so batched planners should
        use (16,)).
      rollout_buckets: batch sizes (in QPs, out of every 16·M rollouts; 16·M is always one)
        the distinct completions of an expansion are solved in (``evaluators.Rollouts``: deep
        nodes draw few distinct ones); more sizes waste fewer QPs but compile more solves
        (batched planners: () for one solve of 16·M).
      parallel_expansions: K, nodes selected (with virtual loss) and expanded per search step,
        all their rollouts one batched solve: K times fewer sequential steps for a GPU.
      virtual_loss: the cost of a virtual visit, relative to the node's mean, added along a
        selected path before the next of the K selections.
      final_plan: 'best_rollout' (the cheapest complete sequence any rollout of the search
        scored; the default) or 'greedy' (the path of lowest mean cost, completed by the
        cheapest rollout of its deepest node). The greedy path inherits the random-completion
        bias of mean node costs and lost to a trot under the planner's own objective from every
        measured root (README: planner quality); without rollouts (value function alone) the
        plan is the greedy one.
      rollout_statistic: how a node's M rollout costs become P̄_n: 'mean' (the paper's Eq. 3:
        the expected cost under uniform random completion) or 'min' (the cheapest completion
        found: an estimate of the best continuation's cost, free of the random tail's bias
        towards short swings; see the README's planner-quality notes).
      rollout_max_swing_legs: the rollout policy's limit on legs in swing at once. 2 (the
        default) draws the random completions uniformly among the allowed contacts with at most
        two feet off the ground (among all allowed ones where none has so few); 4 is the
        paper's uniform completion over every allowed contact,
        whose three- and four-leg swings dominate a node's mean cost and made the search lose
        to a trot under its own objective (README: planner quality). The tree itself still
        expands every allowed contact (``timing``).
      rollout_model: the QPs of an expansion's rollouts: 'shared' (one Hessian for the batch,
        the moment arms of its mean stance feet: one factorisation; the default) or 'exact'
        (each rollout's own condensed QP, its feet at their footholds: one factorisation per
        QP and a matrix-vector product per QP and iteration, for a device where those are
        cheap; see the README's shared-P notes).
    """

    tree_dt: float = 0.08
    horizon: float = 0.64
    rollouts: int = 120
    exploration: float = 0.2
    capacity: int = 1024
    max_expansions: int = 256
    timing: contact.TimingRules = contact.TimingRules()
    swing_weight: float = 20.0
    reference_swing_time: float = 0.24
    value_mix: float = 0.75
    rollout_max_iter: int = 50
    child_buckets: tuple[int, ...] = (4, 8, 16)
    rollout_buckets: tuple[int, ...] = (16, 32, 64, 128, 256, 512, 1024)
    parallel_expansions: int = 1
    virtual_loss: float = 1.0
    final_plan: str = "best_rollout"
    rollout_statistic: str = "mean"
    rollout_max_swing_legs: int = 2
    rollout_model: str = "shared"

    def __post_init__(self):
        if not self.tree_dt > 0:
            raise ValueError(f"tree_dt must be positive, got {self.tree_dt}")
        steps = self.horizon / self.tree_dt
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(f"the horizon {self.horizon} s must be a positive multiple of the "
                             f"tree step {self.tree_dt} s")
        if self.rollouts < 0:
            raise ValueError(f"rollouts must be non-negative, got {self.rollouts}")
        if self.capacity < 1 + contact.NUM_CONTACTS:
            raise ValueError(f"capacity must hold at least the root and 16 children, got "
                             f"{self.capacity}")
        if self.max_expansions < 1:
            raise ValueError(f"max_expansions must be at least 1, got {self.max_expansions}")
        if not 0.0 <= self.value_mix <= 1.0:
            raise ValueError(f"value_mix must lie in [0, 1], got {self.value_mix}")
        if not self.child_buckets or any(not 1 <= b <= contact.NUM_CONTACTS
                                         for b in self.child_buckets):
            raise ValueError(f"child_buckets must be sizes in [1, 16], got {self.child_buckets}")
        if any(b < 1 for b in self.rollout_buckets):
            raise ValueError(f"rollout_buckets must be positive sizes, got "
                             f"{self.rollout_buckets}")
        if self.parallel_expansions < 1:
            raise ValueError(f"parallel_expansions must be at least 1, got "
                             f"{self.parallel_expansions}")
        if self.capacity < 1 + self.parallel_expansions * contact.NUM_CONTACTS:
            raise ValueError(f"capacity must hold the root and 16 children per parallel "
                             f"expansion, got {self.capacity}")
        if self.final_plan not in ("greedy", "best_rollout"):
            raise ValueError(f"final_plan must be 'greedy' or 'best_rollout', got "
                             f"{self.final_plan!r}")
        if self.rollout_statistic not in ("mean", "min"):
            raise ValueError(f"rollout_statistic must be 'mean' or 'min', got "
                             f"{self.rollout_statistic!r}")
        if not 0 <= self.rollout_max_swing_legs <= contact.NUM_LEGS:
            raise ValueError(f"rollout_max_swing_legs must lie in [0, 4], got "
                             f"{self.rollout_max_swing_legs}")
        if self.rollout_model not in ("shared", "exact"):
            raise ValueError(f"rollout_model must be 'shared' or 'exact', got "
                             f"{self.rollout_model!r}")
        if self.virtual_loss < 0:
            raise ValueError(f"virtual_loss must be non-negative, got {self.virtual_loss}")

    @property
    def depth(self) -> int:
        """H, the depth of terminal nodes."""
        return round(self.horizon / self.tree_dt)

    def check_mpc(self, mpc: condensed.MPCConfig) -> None:
        """Raises ValueError unless the MPC's horizon is the tree's and its step divides the
        tree step."""
        contact.schedule_ratio(self.tree_dt, mpc.dt)
        mpc_horizon = mpc.horizon * mpc.dt
        if abs(mpc_horizon - self.horizon) > 1e-6:
            raise ValueError(f"the planner's horizon ({self.horizon} s) must equal the MPC's "
                             f"({mpc.horizon} × {mpc.dt} s = {mpc_horizon:g} s)")


class Root(NamedTuple):
    """What the planner starts from (a pytree; add a leading axis to plan for many robots).

    Attributes:
      problem: the MPC problem now (state, reference over the horizon, contact, feet).
      timers: the measured contact state and swing/stance timers.
      prediction: the problem's states as an affine function of the contact wrenches
        (``condensed.wrench_prediction``), from which every rollout's QP is built. It does not
        depend on the node, so the planner computes it from ``problem`` once at the start of
        every plan (:func:`with_prediction`; one given is replaced, so it cannot be stale).
        None outside a plan: an evaluator called on its own then computes its own.
    """

    problem: condensed.Problem
    timers: contact.ContactState
    prediction: condensed.WrenchPrediction | None = None


def with_prediction(root: Root, setup: MPCSetup) -> Root:
    """``root`` with the ``prediction`` of its problem."""
    return root._replace(prediction=condensed.wrench_prediction(root.problem, setup.robot,
                                                                setup.mpc))


class PlanResult(NamedTuple):
    """The outcome of a search.

    Attributes:
      sequence: [H, 4] bool planned contacts, one per tree step.
      schedule: [N, 4] bool the same at the MPC step (the MPC's contact schedule).
      first_contact: [4] bool the contact to apply now.
      cost: [] mean cost of the plan's deepest tree node.
      status: [] int32 :class:`Status` code.
      expansions: [] int32 expansions run.
      nodes: [] int32 nodes in the tree.
      qps: [] int32 QPs solved (the padding of the rollout buckets included).
      tree: the search tree (node records for the dataset: see ``value.node_features``).
    """

    sequence: jax.Array
    schedule: jax.Array
    first_contact: jax.Array
    cost: jax.Array
    status: jax.Array
    expansions: jax.Array
    nodes: jax.Array
    qps: jax.Array
    tree: Tree


class _Search(NamedTuple):
    tree: Tree
    key: jax.Array
    expansions: jax.Array
    status: jax.Array
    qps: jax.Array


def select(tree: Tree, exploration: float) -> jax.Array:
    """Index of the node to expand next: the LCB descent from the root (see the module doc).

    Every node's child of lowest LCB is computed at once (one pass over the [C, 16] children),
    then the descent follows those pointers for ``depth_limit`` static steps, staying put at a
    node it cannot descend from: no data-dependent loop condition (which on a GPU would cost a
    device-to-host copy per step), and no chain of small per-step kernels."""
    means = tree.mean_cost()
    safe, usable = _children(tree)
    scale = jnp.where(jnp.isfinite(means), jnp.maximum(jnp.abs(means), 1e-9), 1.0)  # no NaN
    normalised = means[safe] / scale[:, None]                 # in the rows of unvisited nodes
    bonus = exploration * jnp.sqrt(jnp.log(jnp.maximum(tree.visits, 1))[:, None] /
                                   jnp.maximum(tree.visits[safe], 1))
    descend = tree.expanded & ~tree.dead_end & (tree.depth < tree.depth_limit)
    return _descend(tree, safe, jnp.where(usable, normalised - bonus, jnp.inf), descend)


def _children(tree: Tree) -> tuple[jax.Array, jax.Array]:
    """(safe [C, 16] child indices, 0 where absent; usable [C, 16]: present, not a dead end)."""
    safe = jnp.maximum(tree.children, 0)
    return safe, (tree.children >= 0) & ~tree.dead_end[safe]


def _descend(tree: Tree, safe: jax.Array, score: jax.Array, descend: jax.Array) -> jax.Array:
    """The node reached from the root by moving ``depth_limit`` times to the child (of ``safe``,
    see :func:`_children`) of lowest ``score`` [C, 16] from every node where ``descend`` [C]
    holds, staying put elsewhere."""
    best = jnp.take_along_axis(safe, jnp.argmin(score, axis=1)[:, None], axis=1)[:, 0]
    next_node = jnp.where(descend, best, jnp.arange(tree.capacity))
    node = jnp.asarray(Tree.ROOT_INDEX, jnp.int32)
    for _ in range(tree.depth_limit):
        node = next_node[node]
    return node


class Candidates(NamedTuple):
    """The 16 candidate children of a node being expanded (add a leading axis for several).

    Attributes:
      feasible: [16] bool the timing rules allow the contact.
      actions: [16] int32 contact index (infeasible slots repeat the first feasible one).
      states: ContactState [16, 4] after the contact.
      sequences: [16, H] int32 the children's paths (UNSET beyond their depth).
      depth: [] int32 the node's depth.
      path: [H] int32 the node's path.
    """

    feasible: jax.Array
    actions: jax.Array
    states: contact.ContactState
    sequences: jax.Array
    depth: jax.Array
    path: jax.Array


def candidates(tree: Tree, node: jax.Array, config: PlannerConfig) -> Candidates:
    """The candidate children of ``node`` under the timing rules (expansion, first half)."""
    parent_state = jax.tree.map(lambda a: a[node], tree.state)
    feasible = contact.feasible_contacts(parent_state, config.timing)          # [16]
    actions = jnp.arange(contact.NUM_CONTACTS, dtype=jnp.int32)
    padded = jnp.where(feasible, actions, jnp.argmax(feasible).astype(jnp.int32))
    states = jax.vmap(lambda a: contact.advance(parent_state, jnp.asarray(contact.CONTACTS)[a],
                                                config.tree_dt))(padded)
    depth, path = tree.depth[node], tree.sequence[node]
    sequences = path[None, :].repeat(contact.NUM_CONTACTS, 0)
    sequences = jax.vmap(lambda s, a: s.at[depth].set(a, mode="drop"))(sequences, padded)
    return Candidates(feasible, padded, states, sequences, depth, path)


def expand(tree: Tree, nodes: jax.Array, active: jax.Array, key: jax.Array, root: Root,
           params: Any, *, config: PlannerConfig,
           evaluator: evaluators.Evaluator) -> tuple[Tree, jax.Array]:
    """Adds every feasible child of the ``active`` ones of ``nodes`` [K], scores them all with
    one call of ``evaluator`` and backpropagates their costs.

    Returns the tree and the number of QPs solved."""
    kids = jax.vmap(lambda n: candidates(tree, n, config))(nodes)               # [K, 16, …]
    feasible = kids.feasible & active[:, None]
    scores = evaluator(params, key, root, _per_child(kids.sequences), _per_child(feasible))
    cost = jnp.where(jnp.isfinite(scores.cost), scores.cost, jnp.finfo(jnp.float32).max / 1e6)
    scores = scores._replace(cost=cost)
    tree = _add_children(tree, kids, scores, nodes=nodes, active=active, feasible=feasible)
    per_node = jnp.where(feasible, cost.reshape(feasible.shape), 0.0).sum(axis=1)
    for k in range(nodes.shape[0]):
        tree = backpropagate(tree, jnp.where(active[k], nodes[k], Tree.NO_PARENT),
                             jnp.sum(feasible[k]), per_node[k])
    return tree, scores.qps


def _per_child(a: jax.Array) -> jax.Array:
    """[K, 16, …] (per expanded node and candidate) → [K·16, …]."""
    return a.reshape((-1,) + a.shape[2:])


def _add_children(tree: Tree, kids: Candidates, scores: evaluators.Evaluation, *,
                  nodes: jax.Array, active: jax.Array, feasible: jax.Array) -> Tree:
    """Writes the ``feasible`` [K, 16] scored candidate children of ``nodes`` [K] into the tree,
    in slots numbered node by node, and marks the ``active`` [K] nodes expanded (a dead end if
    none of its candidates is feasible); an inactive node changes nothing (its writes are
    dropped: no data-dependent branch)."""
    K = nodes.shape[0]
    flat = _per_child(feasible)
    slots = jnp.where(flat, tree.node_count + jnp.cumsum(flat) - 1, tree.capacity)
    targets = jnp.where(active, nodes, tree.capacity)
    actions = jnp.tile(jnp.arange(contact.NUM_CONTACTS, dtype=jnp.int32), K)
    states, sequences = jax.tree.map(_per_child, (kids.states, kids.sequences))
    return dataclasses.replace(
        tree,
        parent=update(tree.parent, jnp.repeat(nodes, contact.NUM_CONTACTS), slots),
        action=update(tree.action, actions, slots),
        depth=update(tree.depth, jnp.repeat(kids.depth + 1, contact.NUM_CONTACTS), slots),
        sequence=update(tree.sequence, sequences, slots),
        state=jax.tree.map(lambda field, new: update(field, new, slots), tree.state, states),
        visits=update(tree.visits, jnp.ones_like(slots), slots),
        cost_sum=update(tree.cost_sum, scores.cost, slots),
        rollout_cost=update(tree.rollout_cost, scores.rollout_cost, slots),
        value_cost=update(tree.value_cost, scores.value_cost, slots),
        node_cost=update(tree.node_cost, scores.cost, slots),
        completion=update(tree.completion, scores.completion, slots),
        completion_cost=update(tree.completion_cost, scores.completion_cost, slots),
        children=tree.children.at[targets].set(
            jnp.where(feasible, slots.reshape(feasible.shape), Tree.UNVISITED), mode="drop"),
        expanded=tree.expanded.at[targets].set(True, mode="drop"),
        dead_end=tree.dead_end.at[targets].set(~jnp.any(feasible, axis=1), mode="drop"),
        node_count=tree.node_count + jnp.sum(flat),
    )


def backpropagate(tree: Tree, node: jax.Array, visits: jax.Array, cost: jax.Array) -> Tree:
    """Adds ``visits`` simulations of total ``cost`` to ``node`` and all its ancestors; an
    ancestor all of whose children are dead ends becomes one too. A ``node`` of NO_PARENT
    changes nothing.

    The path to the root holds at most ``depth_limit + 1`` nodes (NO_PARENT past the root, whose
    writes are dropped), all written at once: the i-th node of the path is a dead end if it is
    expanded, its children off the path are dead ends (or absent) and the (i−1)-th node is one."""
    path = [jnp.asarray(node, jnp.int32)]
    for _ in range(tree.depth_limit):
        path.append(jnp.where(path[-1] >= 0, tree.parent[jnp.maximum(path[-1], 0)],
                              Tree.NO_PARENT))
    below = jnp.stack([jnp.asarray(tree.capacity, jnp.int32)] + path[:-1])   # the path's child
    path = jnp.stack(path)                                                    # [depth_limit + 1]
    safe = jnp.maximum(path, 0)
    kids = tree.children[safe]                                                # [·, 16]
    settled = (kids < 0) | tree.dead_end[jnp.maximum(kids, 0)] | (kids == below[:, None])
    own = tree.expanded[safe] & jnp.all(settled, axis=1)
    dead = jnp.cumsum(~own) == 0
    target = jnp.where(path >= 0, path, tree.capacity)       # past the root: dropped
    return dataclasses.replace(
        tree, visits=tree.visits.at[target].add(visits, mode="drop"),
        cost_sum=tree.cost_sum.at[target].add(cost, mode="drop"),
        dead_end=tree.dead_end.at[target].set(dead, mode="drop"))


def best_sequence(tree: Tree) -> tuple[jax.Array, jax.Array]:
    """(sequence [H] contact indices, node): greedy path of lowest mean cost, completed by the
    cheapest rollout of its deepest node."""
    means = tree.mean_cost()
    safe, usable = _children(tree)
    descend = tree.expanded & jnp.any(usable, axis=1) & (tree.depth < tree.depth_limit)
    node = _descend(tree, safe, jnp.where(usable, means[safe], jnp.inf), descend)
    return tree.completion[node], node


def select_many(tree: Tree, count: int, exploration: float,
                virtual_loss: float) -> jax.Array:
    """[count] nodes to expand at once: each selection descends as :func:`select` on the tree
    with a virtual visit of cost (1 + virtual_loss)·mean added along the paths chosen before it
    (batched MCTS's virtual loss), so later selections look elsewhere. May repeat a node."""
    nodes, virtual = [], tree
    for _ in range(count):
        node = select(virtual, exploration)
        nodes.append(node)
        loss = (1.0 + virtual_loss) * virtual.mean_cost()[node]
        virtual = backpropagate(virtual, node, jnp.ones((), jnp.int32), loss)
    return jnp.stack(nodes)


def _search(search: _Search, root: Root, params: Any, max_steps: int,
            ticket: jax.Array | None = None, *, config: PlannerConfig,
            evaluator: evaluators.Evaluator) -> _Search:
    """Runs the search loop for at most ``max_steps`` more search steps, each selecting and
    expanding up to K = ``parallel_expansions`` nodes (jittable); with a deadline ``ticket``
    (``deadline.DEADLINES.until``) a step starts only while ``deadline.may_start`` says it
    fits."""
    width = config.parallel_expansions

    def body(carry):
        search, step = carry
        tree = search.tree
        nodes = select_many(tree, width, config.exploration, config.virtual_loss)
        terminal = tree.depth[nodes] >= config.depth
        full = tree.node_count + width * contact.NUM_CONTACTS > tree.capacity
        root_dead = tree.dead_end[Tree.ROOT_INDEX]
        status = jnp.where(root_dead, Status.FAILED, jnp.where(
            terminal[0], Status.CONVERGED, jnp.where(full, Status.CAPPED, Status.RUNNING)))
        # The first selection decides the status; later ones only add work: not terminal, not
        # chosen before, and within the expansion caps.
        repeated = jnp.any((nodes[:, None] == nodes[None, :]) & jnp.tri(width, k=-1, dtype=bool),
                           axis=1)
        room = config.max_expansions - search.expansions
        active = (status == Status.RUNNING) & ~terminal & ~repeated & (jnp.arange(width) < room)
        key, sub = jax.random.split(search.key)
        tree, qps = jax.lax.cond(status == Status.RUNNING, lambda: expand(
            tree, nodes, active, sub, root, params, config=config, evaluator=evaluator),
            lambda: (tree, jnp.zeros((), jnp.int32)))
        expansions = search.expansions + jnp.sum(active)
        status = jnp.where((status == Status.RUNNING) & (expansions >= config.max_expansions),
                           Status.CAPPED, status)
        return _Search(tree, key, expansions, status.astype(jnp.int32), search.qps + qps), step + 1

    def cond(carry):
        search, step = carry
        go = (search.status == Status.RUNNING) & (step < max_steps)
        return go if ticket is None else go & deadline.may_start(ticket)

    return jax.lax.while_loop(cond, body, (search, jnp.zeros((), jnp.int32)))[0]


def check_root(root: Root, setup: MPCSetup) -> None:
    """Raises ValueError naming the field of ``root`` whose trailing shape is wrong (a leading
    batch shape is allowed). Values are checked inside the search: a root with non-finite
    state, feet or reference, or non-finite or negative timers, gives status FAILED."""
    horizon = setup.mpc.horizon
    expected = {"problem.state": (root.problem.state, (12,)),
                "problem.reference": (root.problem.reference, (horizon + 1, 12)),
                "problem.contact": (root.problem.contact, (contact.NUM_LEGS,)),
                "problem.feet": (root.problem.feet, (contact.NUM_LEGS, 3)),
                "timers.contact": (root.timers.contact, (contact.NUM_LEGS,)),
                "timers.swing_time": (root.timers.swing_time, (contact.NUM_LEGS,)),
                "timers.stance_time": (root.timers.stance_time, (contact.NUM_LEGS,))}
    for name, (array, tail) in expected.items():
        shape = jnp.shape(array)
        if shape[len(shape) - len(tail):] != tail:
            raise ValueError(f"root.{name} must have shape [..., {', '.join(map(str, tail))}], "
                             f"got {list(shape)}")


def valid_root(root: Root) -> jax.Array:
    """[] bool: the root's state, feet and reference are finite and its timers finite and
    non-negative (a planner fails a root that is not)."""
    timers = jnp.stack([root.timers.swing_time, root.timers.stance_time])
    return jnp.all(jnp.isfinite(root.problem.state)) & jnp.all(jnp.isfinite(
        root.problem.feet)) & jnp.all(jnp.isfinite(root.problem.reference)) & jnp.all(
        jnp.isfinite(timers)) & jnp.all(timers >= 0)


def _start(key: jax.Array, root: Root, config: PlannerConfig) -> _Search:
    tree = init_tree(root.timers, config.capacity, config.depth)
    status = jnp.where(valid_root(root), Status.RUNNING, Status.FAILED).astype(jnp.int32)
    return _Search(tree, key, jnp.zeros((), jnp.int32), status, jnp.zeros((), jnp.int32))


def _result(search: _Search, config: PlannerConfig, setup: MPCSetup) -> PlanResult:
    tree = search.tree
    indices, node = best_sequence(tree)
    if config.final_plan == "best_rollout":
        cheapest = jnp.argmin(tree.completion_cost).astype(jnp.int32)
        found = jnp.isfinite(tree.completion_cost[cheapest])
        indices = jnp.where(found, tree.completion[cheapest], indices)
        node = jnp.where(found, cheapest, node)
    # Before any expansion (or for a failed root) keep the current contact over the horizon.
    current = contact.contact_index(tree.state.contact[Tree.ROOT_INDEX])
    indices = jnp.where(indices >= 0, indices, current)
    sequence = jnp.asarray(contact.CONTACTS)[indices]
    status = jnp.where(search.status == Status.RUNNING, Status.CAPPED, search.status)
    return PlanResult(sequence, contact.to_schedule(sequence, config.tree_dt, setup.mpc.dt),
                      sequence[0], tree.mean_cost()[node], status.astype(jnp.int32),
                      search.expansions, tree.node_count, search.qps, tree)


def check_inputs(root: Root, config: PlannerConfig, setup: MPCSetup) -> None:
    """Raises ValueError where ``config`` or the shapes of ``root`` do not match ``setup``
    (:meth:`PlannerConfig.check_mpc`, :func:`check_root`): what every planner checks first."""
    config.check_mpc(setup.mpc)
    check_root(root, setup)


def _checked(root: Root, config: PlannerConfig, setup: MPCSetup,
             evaluator: evaluators.Evaluator | None) -> evaluators.Evaluator:
    """:func:`check_inputs`, then ``evaluator``, or the default,
    ``evaluators.Rollouts(config, setup)``, where it is None. Resolved before any jitted call,
    so that a call without an evaluator and one with its equal share one compiled program."""
    check_inputs(root, config, setup)
    return evaluators.Rollouts(config, setup) if evaluator is None else evaluator


def plan(key: jax.Array, root: Root, params: Any = None, *, config: PlannerConfig,
         setup: MPCSetup, evaluator: evaluators.Evaluator | None = None) -> PlanResult:
    """Plans the contact sequence from ``root`` (see the module doc).

    Args:
      key: PRNG key (the same key gives the same plan).
      root: MPC problem and contact timers now.
      params: the evaluator's parameters (e.g. value-function weights; None for rollouts).
      config: search settings (static); its horizon must be the MPC's.
      setup: robot, MPC and solver settings (static).
      evaluator: scores new nodes (``mcts_jax.evaluators``; static); default: rollouts,
        ``evaluators.Rollouts(config, setup)``.

    Returns:
      A :class:`PlanResult`. ``jax.vmap`` over (key, root) plans for many robots at once.
    """
    evaluator = _checked(root, config, setup, evaluator)
    return _plan_jit(key, root, params, config=config, setup=setup, evaluator=evaluator)


def _plan(key: jax.Array, root: Root, params: Any, *, config: PlannerConfig,
          setup: MPCSetup, evaluator: evaluators.Evaluator) -> PlanResult:
    """``plan`` with its evaluator given (jitted as ``_plan_jit``)."""
    root = with_prediction(root, setup)
    search = _search(_start(key, root, config), root, params, config.max_expansions,
                     config=config, evaluator=evaluator)
    return _result(search, config, setup)


_plan_jit = jax.jit(_plan, static_argnames=("config", "setup", "evaluator"))
_start_jit = jax.jit(_start, static_argnames=("config",))
_search_jit = jax.jit(_search, static_argnames=("config", "evaluator"))
_result_jit = jax.jit(_result, static_argnames=("config", "setup"))
_with_prediction_jit = jax.jit(with_prediction, static_argnames=("setup",))


def plan_with_budget(key: jax.Array, root: Root, params: Any = None, *,
                     config: PlannerConfig, setup: MPCSetup,
                     evaluator: evaluators.Evaluator | None = None,
                     late_evaluator: evaluators.Evaluator | None = None,
                     late_after: float = 0.5, budget: float = 0.08,
                     clock: Callable[[], float] = time.perf_counter) -> PlanResult:
    """``plan`` under a wall-clock budget [s], as the control loop runs it.

    Each phase of the search is one jitted call that asks the host clock before every search
    step (``mcts_jax.deadline``): a step starts only if the longest step of its phase so far
    would still end within the budget (an expansion's cost depends on how many children it
    scores, so the last one is a poor predictor). Each step selects and expands K =
    ``parallel_expansions`` nodes, as ``plan`` does, so with a budget that never ends the two
    give the same tree. With a ``late_evaluator``, once ``late_after`` of the budget is spent
    new nodes are scored by it instead (the paper's hybrid planner switches to the value
    function alone when its time runs short, so the search can still reach the horizon;
    ``evaluators.late_for_planner`` gives that one). Stops with status CAPPED when the budget
    ends first. ``clock`` [s] is the time the budget is counted in.

    The first call of each evaluator compiles (seconds): before the control loop starts, call
    it once with a large budget and ``late_after=1`` and once with ``late_after=0``.
    """
    evaluator = _checked(root, config, setup, evaluator)
    start = clock()
    root = _with_prediction_jit(root, setup=setup)
    search = _start_jit(key, root, config=config)
    phases = [(evaluator, budget if late_evaluator is None else late_after * budget)]
    if late_evaluator is not None:
        phases.append((late_evaluator, budget))
    steps = jnp.asarray(config.max_expansions, jnp.int32)
    for phase_evaluator, until in phases:
        with deadline.DEADLINES.until(start + until, clock) as ticket:
            search = _search_jit(search, root, params, steps, jnp.asarray(ticket, jnp.int32),
                                 config=config, evaluator=phase_evaluator)
            jax.block_until_ready(search.status)     # the ticket must outlive the call
    return _result_jit(search, config=config, setup=setup)
