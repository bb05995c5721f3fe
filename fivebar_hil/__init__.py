"""fivebar-hil: hardware-in-the-loop harness for a 5-bar-linkage robot with a flexible last link."""
__version__ = "0.1.0"


class _CanWithoutAsammdf:
    """Import python-can, when first imported, without its optional MF4 support.

    python-can imports asammdf at its own import whenever asammdf is installed (for ``can.io``'s MF4
    reader and writer), and asammdf imports pandas, canmatrix and sympy: about a second more at the
    start of every process of the harness (each command, the plant process, the run's helpers).
    The harness writes its MDF files with asammdf itself, after a run
    (:mod:`fivebar_hil.records.cycles_mdf`), so python-can is imported as if asammdf were absent
    (``can.MF4Writer`` / ``can.MF4Reader`` are then unavailable in a harness process); asammdf itself
    imports as usual afterwards. The hook is a finder on ``sys.meta_path`` that acts on the first
    ``import can`` only, so a command that needs no bus (``--help``, a refused argument) imports none.
    """

    def find_spec(self, name, path=None, target=None):
        """The spec of ``can`` with a loader that hides asammdf while it runs; None for anything else."""
        import sys

        if name != "can":
            return None
        sys.meta_path.remove(self)
        import importlib.util

        spec = importlib.util.find_spec("can")
        if spec is None or spec.loader is None or "asammdf" in sys.modules:
            return spec
        real = spec.loader

        class _Loader:
            def create_module(self, s):
                return real.create_module(s)

            def exec_module(self, module):
                sys.modules["asammdf"] = None  # python-can's "try: import asammdf" fails at once
                try:
                    real.exec_module(module)
                finally:
                    if sys.modules.get("asammdf", 0) is None:
                        del sys.modules["asammdf"]

        spec.loader = _Loader()
        return spec


def _install_can_hook() -> None:
    import sys

    if "can" not in sys.modules and not any(isinstance(f, _CanWithoutAsammdf) for f in sys.meta_path):
        sys.meta_path.insert(0, _CanWithoutAsammdf())


_install_can_hook()
