"""The extract stage: a frozen 4D teacher's per-token features into the feature cache.

Teachers are registered here by name and imported on first use."""

from wam4d.registry import Registry

TEACHERS = Registry("teacher", {
    "oracle": "wam4d.extract.oracle:OracleTeacher",
    "geometric": "wam4d.extract.geometric:GeometricTeacher",
    "random": "wam4d.extract.random_teacher:RandomTeacher",
    "shuffled": "wam4d.extract.shuffled:ShuffledTeacher",
    "trace_anything": "wam4d.extract.trace_anything:TraceAnythingTeacher",
})
