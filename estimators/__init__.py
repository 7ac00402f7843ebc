"""Online contact estimation (CAN decode, stream assembly, EKF). Not built yet: see the issue tracker."""
