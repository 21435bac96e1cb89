"""DAMMRL workbench: identification, multiple-model design, dual-agent RL and deployment for ankle rehabilitation."""

__version__ = "0.1.0"
