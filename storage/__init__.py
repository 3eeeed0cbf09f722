"""Writing files safely, the layer just above config: every output msapr writes goes through
:mod:`msapr.storage.atomic` (temporary name, fsync, rename, directory fsync)."""
