"""Protocol-level stand-ins for the slave's hardware, sharing one simulated world: a KUKA
controller speaking FRI and an ATI Net F/T speaking RDT, both on 127.0.0.1. The real `fri`
and `netft` drivers talk to them exactly as to the hardware (`configs/slave-sim-fri.toml`).

The robot's tool moves by the FRI stand-in's joint dynamics; the environment's force at the
tool (in the bridge's world frame: base frame minus `origin`) is what the Net F/T stand-in
measures and what the FRI stand-in reports as external joint torque (J^T f).
"""

from __future__ import annotations

from collections.abc import Sequence

from bridge.control.tasks import TASKS
from sim_backends.environments import make_environment
from sim_backends.standins.fri import SimKukaController
from sim_backends.standins.netft import SimNetFT

Vec3 = tuple[float, float, float]


class SlaveStandins:
    def __init__(
        self,
        env: str = "quadratic",
        task: str = "press",
        seed: int = 0,
        fri_port: int = 30200,
        netft_port: int = 49152,
        send_period_ms: int = 2,
        model: str = "iiwa14",
        tool: Sequence[float] = (0.0, 0.0, 0.0),
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        counts_per_force: float = 1e6,
        noise_std: float = 0.01,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
        self.env = make_environment(env, extent=TASKS[task]().extent)
        self.origin = tuple(float(c) for c in origin)
        self.fri = SimKukaController(
            client_port=fri_port,
            send_period_ms=send_period_ms,
            model=model,
            tool=tool,
            env_force=self._force_base,
        )
        self.netft = SimNetFT(
            port=netft_port,
            counts_per_force=counts_per_force,
            force_fn=self._force_now,
            noise_std=noise_std,
            seed=seed,
        )

    def _world(self, p_base: Vec3) -> Vec3:
        o = self.origin
        return (p_base[0] - o[0], p_base[1] - o[1], p_base[2] - o[2])

    def _force_base(self, p_base: Vec3, v: Vec3) -> Vec3:
        return self.env.force(self._world(p_base), v)

    def _force_now(self) -> Vec3:
        return self._force_base(self.fri.tool_position(), self.fri.tool_velocity())

    def tool_world(self) -> Vec3:
        return self._world(self.fri.tool_position())

    def start(self) -> SlaveStandins:
        self.netft.start()
        self.fri.start()
        return self

    def close(self) -> None:
        self.fri.close()
        self.netft.close()

    def __enter__(self) -> SlaveStandins:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
