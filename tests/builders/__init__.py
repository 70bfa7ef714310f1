"""Test data builders (synthetic rigs and boards, hand tracks, scenes, strategies, policies, tiny raw trees).

Imported by the tests as `builders` (pytest puts tests/ on sys.path) and by the bench scripts, which add tests/ to
sys.path. Production code never imports them; the sample data set of `make demo` is pipeline.sim.sample.
"""
