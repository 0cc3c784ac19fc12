"""Fleet health reports (`pneudiag report`): many logs, one history, trends and forecasts.

    discover   find logs (folders, globs) and name them by content hash
    config     rigs, rules and reader options, and the hash that keys the history
    tasks      the one task: read a log, diagnose each actuator, fit its health indicators
    indicators which fault sizes are tracked, how they are fitted, their alarm sizes
    runners    where tasks run: inline, a local process pool, a dask.distributed cluster
    history    the SQLite history (WAL; the report process the only writer)
    trends     weighted least-squares trends, significance, time to alarm
    health     the fleet's health from the history; the pneudiag.health/1 document
    figures    timeline and indicator plots (matplotlib)
    render     health.html, health.md, health.json, written atomically
    lock       one run at a time per history
    run        one run, start to end
"""
