"""Environments: the JAX functional multi-agent API, PlumeSearch and its hybrid decision layer,
source seeking, matrix games, and PettingZoo adapters."""

from infomarl.envs.base import Box, Discrete, MultiAgentEnv, Plan
from infomarl.envs.hybrid import HybridPlumeSearch, HybridRewardConfig
from infomarl.envs.matrix_game import MatrixGame
from infomarl.envs.plume_search import MOVES, AgentView, PlumeSearch, PlumeSearchState
from infomarl.envs.source_seeking import SeekingState, SeekingView, SourceSeeking
from infomarl.envs.spec import EnvSpec, env_spec, vectorize

__all__ = ["MultiAgentEnv", "Box", "Discrete", "Plan", "PlumeSearch", "PlumeSearchState",
           "AgentView", "MOVES", "MatrixGame", "SourceSeeking", "SeekingState", "SeekingView",
           "EnvSpec", "env_spec", "vectorize", "HybridPlumeSearch", "HybridRewardConfig"]
