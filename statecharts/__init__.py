"""The statechart as data, the machine factory that builds a transitions machine from it, and diagrams."""
