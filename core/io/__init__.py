"""File formats: recordings (.npz) and angle series (.mot/.csv)."""
