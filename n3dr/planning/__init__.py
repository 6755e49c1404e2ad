"""n3dr.planning: coverage manager and active viewpoint selection (Algorithm 1, multi-UAV, policies).

Public API (import from the submodules; this package stays import-light because
``n3dr.config`` imports ``n3dr.planning.config``):

* ``policies.decide(CoverageInput, [UavState], PlannerSettings) -> CoverageDecision``,
  ``policies.settings_from_config(config)``, ``policies.opposing_starts``;
* ``coverage`` (pure Algorithm 1 pieces), ``waypoints`` (paths, limits, checks),
  ``assignment`` (multi-UAV), ``adapter.CoverageManager`` (asyncio), ``io`` (PLY, cameras).
"""
