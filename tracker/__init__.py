"""facetrack's tracker: the face model and the hierarchical deformable tracker."""
