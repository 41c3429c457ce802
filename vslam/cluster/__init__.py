"""Running many sequences at once: on a process pool or a Ray cluster (`ray_adapter`), with
folders shipped as bytes (`archive`)."""
