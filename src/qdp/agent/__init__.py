"""The hierarchy: the planner's queries executed by the low-level policy (``qdp demo``)."""

from qdp.agent.hierarchy import (
    AgentConfig,
    EpisodeObserver,
    HierarchicalAgent,
    HierarchyEpisode,
    QueryRecord,
    build_low_level,
    legs_assembled,
    query_name,
)

__all__ = ["AgentConfig", "EpisodeObserver", "HierarchicalAgent", "HierarchyEpisode", "QueryRecord",
           "build_low_level", "legs_assembled", "query_name"]
