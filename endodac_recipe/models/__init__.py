"""Networks of the EndoDAC recipe: DepthNet, Pose-Intrinsics net, lighting modules."""
