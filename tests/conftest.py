"""Test-suite settings: hypothesis runs derandomized (the same examples every run, no example
database), so the suite is deterministic on every machine and in CI."""
from hypothesis import HealthCheck, settings

settings.register_profile(
    "needlerig",
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("needlerig")
