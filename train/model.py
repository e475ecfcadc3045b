"""The networks of the paper (Sec. III, Flax NNX): an MLP of three hidden layers of 512 units
with batch normalisation, dropout and ReLU and a linear output — the value function (one output,
the node cost) and the action-policy baseline (16 logits over the next contact)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from mcts_jax.contact import NUM_CONTACTS


class _Network(nnx.Module):
    """The paper's body (Linear → BatchNorm → ReLU → Dropout, ``layers`` times) and a linear
    output of ``outputs`` units, on inputs standardised with fixed statistics (``input_mean``,
    ``input_scale``, set from the training data)."""

    def __init__(self, features: int, outputs: int, *, hidden: int, layers: int,
                 dropout: float, rngs: nnx.Rngs):
        sizes = [features] + [hidden] * layers
        self.hidden = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:],
                                                                             strict=True)])
        self.norms = nnx.List([nnx.BatchNorm(hidden, rngs=rngs) for _ in range(layers)])
        self.dropout = nnx.Dropout(dropout, rngs=rngs)
        self.output = nnx.Linear(hidden, outputs, rngs=rngs)
        self.input_mean = nnx.Variable(jnp.zeros(features))
        self.input_scale = nnx.Variable(jnp.ones(features))

    def _outputs(self, features: jax.Array) -> jax.Array:
        x = (features - self.input_mean[...]) / self.input_scale[...]
        for linear, norm in zip(self.hidden, self.norms, strict=True):
            x = self.dropout(jax.nn.relu(norm(linear(x))))
        return self.output(x)


class ValueNetwork(_Network):
    """The value function (VF): features [..., F] → predicted node cost [...].

    The output is de-standardised (``output_mean``, ``output_scale``, the training targets'
    statistics), so the network itself works on unit-scale numbers.
    """

    def __init__(self, features: int, *, hidden: int = 512, layers: int = 3,
                 dropout: float = 0.1, rngs: nnx.Rngs):
        super().__init__(features, 1, hidden=hidden, layers=layers, dropout=dropout, rngs=rngs)
        self.output_mean = nnx.Variable(jnp.zeros(()))
        self.output_scale = nnx.Variable(jnp.ones(()))

    def __call__(self, features: jax.Array) -> jax.Array:
        return self._outputs(features)[..., 0] * self.output_scale[...] + self.output_mean[...]


class PolicyNetwork(_Network):
    """The action policy (AP): features [..., F] of a node → logits [..., 16] of its next
    contact (index into ``mcts_jax.contact.CONTACTS``)."""

    def __init__(self, features: int, *, hidden: int = 512, layers: int = 3,
                 dropout: float = 0.1, rngs: nnx.Rngs):
        super().__init__(features, NUM_CONTACTS, hidden=hidden, layers=layers, dropout=dropout,
                         rngs=rngs)

    def __call__(self, features: jax.Array) -> jax.Array:
        return self._outputs(features)


NETWORKS = {"vf": ValueNetwork, "ap": PolicyNetwork}


@functools.cache
def _apply(graphdef):
    def value_fn(state, features):
        return nnx.merge(graphdef, state)(features)
    return value_fn


def network_function(model: ValueNetwork | PolicyNetwork):
    """(function, params) of a network for the planner: ``function(params, features [K, F])``
    gives the VF's costs [K] or the AP's logits [K, 16].

    The model is put in evaluation mode (batch statistics, no dropout). The same function object
    is returned for every model of the same structure, so jitted planners are reused.
    """
    model.eval()
    graphdef, state = nnx.split(model)
    return _apply(graphdef), state
