"""needlerig: plan and run steerable flexible-needle insertions to several targets from one port."""
__version__ = "0.1.0"
