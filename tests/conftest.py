"""Session set-up shared by every test folder."""


def pytest_sessionstart(session) -> None:
    """Compiles (or loads from numba's on-disk cache) the compiled kernels once, before
    any test spawns a process: the control step's, the camera's projection, the physics'
    integrator, the vision filters' and their publishing, the ArUco tracker's and the renderer's. On a fresh
    checkout the first compile takes 20-30 s, and a subprocess that had to do it would eat
    into its test's time bounds."""
    from control.kernels import warm_up
    from sim.camera import warm_up as warm_up_camera
    from sim.physics import warm_up as warm_up_physics
    from sim.render import warm_up as warm_up_render
    from vision.aruco import warm_up as warm_up_aruco
    from vision.estimation import warm_up as warm_up_filters
    from vision.pipeline import warm_up as warm_up_publishing

    warm_up()
    warm_up_camera()
    warm_up_physics()
    warm_up_filters()
    warm_up_publishing()
    warm_up_aruco()
    warm_up_render()
