"""Viscous dashpots of the PFC linear model.

F^d = 2 beta sqrt(m_c k) * (relative velocity), m_c = m_i m_j / (m_i + m_j). The normal part
opposes the approach rate; which parts are active is set by ``Config.dp_mode`` (see
:class:`snowjax.params.Config`). History: none.
"""

import jax.numpy as jnp


def dashpot_coefficient(beta, m_c, k):
    """c = 2 beta sqrt(m_c k) [N s m-1]."""
    return 2.0 * beta * jnp.sqrt(m_c * k)


def reduced_mass(m_i, m_j):
    return m_i * m_j / (m_i + m_j)
