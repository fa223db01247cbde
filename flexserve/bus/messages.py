"""Pipeline outputs → bus messages. Pure: the daemon calls these, replay and tests can too."""

from __future__ import annotations

import numpy as np

from flexserve.bus.schema import Estimate, ReferenceNormal, RobotState, WrenchBatch
from flexserve.core.pipeline import PipelineOutput
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.devices.netft import WrenchBlock
from flexserve.devices.rtde import RTDEBlock
from flexserve.estimation.contact import contact_force_world, contact_point
from flexserve.model import BeamModel, ToolMount


def wrench_batch(robot_id: str, stamp_ns: int, block: WrenchBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> WrenchBatch:
    """Every raw sample of one block, with host-clock (epoch ns) arrival and reconstructed sample times."""
    return WrenchBatch(
        robot_id=robot_id, stamp_ns=stamp_ns, host_receive_ns=receive_ns, sample_stamp_ns=sample_ns,
        wrench_sensor=block.wrench_sensor, rdt_sequence=block.rdt_sequence, ft_sequence=block.ft_sequence,
        status=block.status,
    )


def robot_states(robot_id: str, stamp_ns: int, block: RTDEBlock, receive_ns: np.ndarray, sample_ns: np.ndarray) -> list[RobotState]:
    """One message per RTDE package (500 Hz)."""
    return [
        RobotState(
            robot_id=robot_id, stamp_ns=stamp_ns, controller_timestamp_s=float(block.timestamp_s[i]),
            host_receive_ns=int(receive_ns[i]), sample_stamp_ns=int(sample_ns[i]),
            tcp_pose_base=block.tcp_pose[i], tcp_speed_base=block.tcp_speed[i], robot_mode=int(block.robot_mode[i]),
            safety_mode=int(block.safety_mode[i]), runtime_state=int(block.runtime_state[i]),
        )
        for i in range(len(block))
    ]


def estimates(
    robot_id: str, stamp_ns: int, out: PipelineOutput, sample_ns: np.ndarray, ft_sequence: np.ndarray,
    models: dict[str, BeamModel], mount: ToolMount,
) -> list[Estimate]:
    """One batched message per estimator. The primary carries the contact point, its velocity and the
    normal; the others carry their own tip position and force (contact point and normal NaN)."""
    messages = []
    k = out.n_samples
    nan3 = np.full((k, 3), np.nan)
    for name, e in out.estimates.items():
        model = models[name]
        tip_nozzle = model.tip_position(e.q[:, 0], e.q[:, 1])
        force_nozzle = np.column_stack([-e.axial_force_N, e.tip_force_N])
        primary = name == out.primary
        in_contact = out.in_contact
        messages.append(Estimate(
            robot_id=robot_id, stamp_ns=stamp_ns, estimator=name, n_elements=model.params.n_elements,
            sample_stamp_ns=sample_ns, ft_sequence=ft_sequence, q=e.q, tip_position_nozzle=tip_nozzle,
            tip_position_world=contact_point(out.tcp_pose, tip_nozzle, mount),
            tip_force_nozzle=force_nozzle, tip_force_world=contact_force_world(out.tcp_pose, force_nozzle, mount),
            axial_force_N=e.axial_force_N,
            contact_point_world=np.where(in_contact[:, None], out.contact.point_m, np.nan) if primary else nan3,
            contact_velocity_world=out.contact.velocity_mps if primary else nan3,
            normal_world=out.normal_world if primary else nan3,
            in_contact=in_contact, valid=out.valid, invalid_reason=np.array(out.invalid_reason, dtype=str),
        ))
    return messages


def step_messages(robot_id: str, stamp_ns: int, step: StepOutput, estimation: EstimationStep, mount: ToolMount,
                  ) -> tuple[list[Estimate], ReferenceNormal | None]:
    """The Estimate of each estimator and, in contact on a known surface, the reference normal."""
    out = step.pipeline
    if out is None or out.n_samples == 0:
        return [], None
    batch = estimates(robot_id, stamp_ns, out, step.window_ns, step.window_ft_sequence, estimation.pipeline.models, mount)
    reference = None
    if step.reference_normal_world is not None:
        reference = ReferenceNormal(robot_id=robot_id, stamp_ns=stamp_ns, surface=estimation.config.surface_name,
                                    contact_point_world=out.contact.point_m[-1], normal_world=step.reference_normal_world)
    return batch, reference
