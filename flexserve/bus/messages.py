"""Pipeline outputs → bus messages. Pure: the daemon calls these, replay and tests can too.

The device-side messages (raw wrench batches, robot states) are built in :mod:`flexserve.daemon.device_messages`,
which knows the device blocks.
"""

from __future__ import annotations

import numpy as np

from flexserve.bus.schema import Estimate, ReferenceNormal
from flexserve.core.pipeline import PipelineOutput
from flexserve.core.step import EstimationStep, StepOutput
from flexserve.estimation.contact import contact_force_world, contact_point
from flexserve.model import BeamModel, ToolMount


def estimates(
    robot_id: str, stamp_ns: int, out: PipelineOutput, sample_ns: np.ndarray, ft_sequence: np.ndarray,
    models: dict[str, BeamModel], mount: ToolMount,
) -> list[Estimate]:
    """One batched message per estimator. The primary carries the contact point, its velocity and the
    normal (as the pipeline computed them); the others carry their own tip position and force
    (contact point and normal NaN)."""
    messages = []
    k = out.n_samples
    nan3 = np.full((k, 3), np.nan)
    in_contact, valid = np.asarray(out.in_contact, bool), np.asarray(out.valid, bool)
    reasons = np.array(out.invalid_reason, dtype=str)
    for name, e in out.estimates.items():
        force_nozzle = np.column_stack([-e.axial_force_N, e.tip_force_N])
        if name == out.primary:
            tip_nozzle, tip_world, force_world = out.tip_nozzle_m, out.contact.point_m, out.contact.force_N
            contact = np.where(in_contact[:, None], out.contact.point_m, np.nan)
            velocity, normal = out.contact.velocity_mps, out.normal_world
        else:
            tip_nozzle = models[name].tip_position(e.q[:, 0], e.q[:, 1])
            tip_world, force_world = contact_point(out.tcp_pose, tip_nozzle, mount), contact_force_world(out.tcp_pose, force_nozzle, mount)
            contact = velocity = normal = nan3
        messages.append(Estimate.trusted(
            robot_id=robot_id, stamp_ns=stamp_ns, estimator=name, n_elements=int(models[name].params.n_elements),
            sample_stamp_ns=np.asarray(sample_ns, np.int64), ft_sequence=np.asarray(ft_sequence, np.uint32), q=e.q,
            tip_position_nozzle=tip_nozzle, tip_position_world=tip_world, tip_force_nozzle=force_nozzle,
            tip_force_world=force_world, axial_force_N=e.axial_force_N, contact_point_world=contact,
            contact_velocity_world=velocity, normal_world=normal, in_contact=in_contact, valid=valid, invalid_reason=reasons,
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
        reference = ReferenceNormal.trusted(robot_id=robot_id, stamp_ns=stamp_ns, surface=estimation.config.surface_name,
                                    contact_point_world=out.contact.point_m[-1], normal_world=step.reference_normal_world)
    return batch, reference
