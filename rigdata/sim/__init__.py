"""The rig simulator: random scenes, a virtual five-phone rig, thin-lens dual-pixel rendering."""
