"""The simulator: the synthetic town and its routes (world, route, town), the car (car), the
cameras (render), the driver (driver) and the closed loop as a Gymnasium environment (env).

`drivelog synth` is the driver in it with a recorder (drivelog.synth); `drivelog drive` is a
policy in its environment under a referee (drivelog.drive). Nothing here imports either.
"""
