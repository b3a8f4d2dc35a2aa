"""Built-in sensor profiles (TOML; giga_tof_cl.sensors reads them)."""
