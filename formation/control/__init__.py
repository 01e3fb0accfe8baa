"""Controllers that are not learned: the classical baseline and the execution-time safety
shield that wraps any policy."""
