"""Contact synthesis and grasp quality on the chosen part."""
