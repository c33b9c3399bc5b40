"""Session set-up shared by every test folder."""


def pytest_sessionstart(session) -> None:
    """Compiles (or loads from numba's on-disk cache) the control kernels once, before any
    test spawns a process: on a fresh checkout the first compile takes 10-20 s, and a
    subprocess that had to do it would eat into its test's time bounds."""
    from control.kernels import warm_up

    warm_up()
