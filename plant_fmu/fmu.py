"""Python-side runner of a gantry plant FMU (FMI 2.0 or 3.0 co-simulation).

The hot path (``set_inputs`` + ``do_step`` + ``read``, 5000 times per simulated
second) calls the ctypes functions that fmpy loaded from the FMU's shared library
directly, with value-reference arrays and value buffers allocated once here.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import shutil
import threading
from pathlib import Path

from hil.errors import FMUError

__all__ = ["OPTIONAL_OUTPUTS", "REQUIRED_INPUTS", "REQUIRED_OUTPUTS", "FMUError", "GantryFMU"]

REQUIRED_INPUTS = ("u_x", "u_y", "d_x", "d_y")
REQUIRED_OUTPUTS = ("enc_x", "enc_y", "x", "y", "vx", "vy")
OPTIONAL_OUTPUTS = ("force_x", "force_y")

# fmpy's slave constructor (fmpy.fmi1._FMU.__init__) changes the process's working directory to the
# FMU's binaries folder around dlopen, and back to what it read before: two threads in it at once
# can leave the process in another instance's folder, which that instance's close() then deletes
# (os.getcwd() raises FileNotFoundError in every thread from then on). One constructor at a time.
_CHDIR_IN_FMPY = threading.Lock()

_REAL_TYPES = {"Real", "Float64"}
_INT_TYPES = {"Integer", "Int32"}


# The C functions the runner calls, with their FMI prototypes (fmi2Functions.h, fmi3Functions.h),
# bound here from the FMU's shared library (FMPy's public `dll`) rather than from FMPy's own
# private table of wrapped functions.
_P, _U32P, _I = ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint32), ctypes.c_int
_D, _DP, _SZ, _B = ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.c_size_t, ctypes.c_bool
_PROTOTYPES = {
    "fmi2SetupExperiment": (_P, _I, _D, _D, _I, _D),
    "fmi2Reset": (_P,),
    "fmi2EnterInitializationMode": (_P,),
    "fmi2ExitInitializationMode": (_P,),
    "fmi2SetReal": (_P, _U32P, _SZ, _DP),
    "fmi2GetReal": (_P, _U32P, _SZ, _DP),
    "fmi2GetInteger": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_int32)),
    "fmi2SetInteger": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_int32)),
    "fmi2SetBoolean": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_int32)),
    "fmi2DoStep": (_P, _D, _D, _I),
    "fmi3EnterInitializationMode": (_P, _B, _D, _D, _B, _D),
    "fmi3Reset": (_P,),
    "fmi3ExitInitializationMode": (_P,),
    "fmi3SetFloat64": (_P, _U32P, _SZ, _DP, _SZ),
    "fmi3GetFloat64": (_P, _U32P, _SZ, _DP, _SZ),
    "fmi3GetInt32": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_int32), _SZ),
    "fmi3SetInt32": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_int32), _SZ),
    "fmi3SetBoolean": (_P, _U32P, _SZ, ctypes.POINTER(ctypes.c_bool), _SZ),
    "fmi3DoStep": (_P, _D, _D, _B, ctypes.POINTER(_B), ctypes.POINTER(_B), ctypes.POINTER(_B), _DP),
}

_OPTIONAL = ("fmi2Reset", "fmi3Reset")  # only GantryFMU.restart calls them


def _bind(dll, prefix: str) -> dict:
    """Our own ctypes function objects for the FMI functions of `prefix` in the FMU's library."""
    out = {}
    for name, argtypes in _PROTOTYPES.items():
        if name.startswith(prefix):
            if name in _OPTIONAL and not hasattr(dll, name):
                continue
            address = ctypes.cast(getattr(dll, name), ctypes.c_void_p).value
            out[name] = ctypes.CFUNCTYPE(ctypes.c_int, *argtypes)(address)
    return out


def _closed(*_args):
    raise FMUError("the GantryFMU has been closed")


class GantryFMU:
    """One instance of a gantry plant FMU, initialized and in step mode."""

    time: float
    fmi_version: str

    def __init__(self, path: str | Path, parameters: dict[str, float] | None = None,
                 start_time: float = 0.0, instance_name: str = "gantry"):
        import fmpy

        self._fmu = None
        self._unzipdir = None
        self._initialized = False
        self._in_step = False
        self._closed_flag = False
        self._log: collections.deque[str] = collections.deque(maxlen=20)
        self.path = Path(path)
        self.time = float(start_time)

        md = self._read_model_description()
        variables = self._check_variables(md)
        parameters = dict(parameters or {})
        for name in parameters:
            self._parameter_variable(name)  # raises FMUError for unknown names

        # ---- extract, instantiate, initialize
        try:
            self._unzipdir = fmpy.extract(str(self.path))
            if self.fmi_version == "2.0":
                self._instantiate2(md, instance_name)
            else:
                self._instantiate3(md, instance_name)
            self._bind_hot_path(variables, self.has_force)
            self._start(parameters)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ setup

    def _read_model_description(self):
        """The FMU's modelDescription.xml, once it is known to be a co-simulation FMU of FMI 2.0
        or 3.0 (sets `model_description` and `fmi_version`)."""
        from fmpy import read_model_description

        if not self.path.is_file():
            raise FMUError(f"FMU file not found: {self.path}")
        try:
            md = read_model_description(str(self.path))
        except Exception as e:  # fmpy raises plain Exceptions
            raise FMUError(f"{self.path}: cannot read modelDescription.xml: {e}") from e
        self.model_description = md
        if md.fmiVersion == "2.0":
            self.fmi_version = "2.0"
        elif md.fmiVersion.startswith("3."):
            self.fmi_version = "3.0"
        else:
            raise FMUError(f"{self.path}: FMI version {md.fmiVersion} is not supported "
                           f"(need 2.0 or 3.0)")
        if md.coSimulation is None:
            raise FMUError(f"{self.path}: not a co-simulation FMU (no <CoSimulation> element)")
        return md

    def _check_variables(self, md) -> dict:
        """The FMU's variables by name, once the bench's inputs and outputs are there with their
        types and causalities (sets `has_force`: whether it has the optional force outputs)."""
        variables = {v.name: v for v in md.modelVariables}
        missing = [n for n in REQUIRED_INPUTS + REQUIRED_OUTPUTS if n not in variables]
        if missing:
            raise FMUError(f"{self.path}: missing required variable(s): {', '.join(missing)}")
        for n in REQUIRED_INPUTS:
            v = variables[n]
            if v.causality != "input" or v.type not in _REAL_TYPES:
                raise FMUError(f"{self.path}: variable {n} must be a Real/Float64 input "
                               f"(is {v.type}, causality={v.causality})")
        for n in REQUIRED_OUTPUTS + OPTIONAL_OUTPUTS:
            v = variables.get(n)
            if v is None:
                continue
            want = _INT_TYPES if n.startswith("enc_") else _REAL_TYPES
            if v.causality != "output" or v.type not in want:
                kind = "Integer/Int32" if n.startswith("enc_") else "Real/Float64"
                raise FMUError(f"{self.path}: variable {n} must be a {kind} output "
                               f"(is {v.type}, causality={v.causality})")
        self._variables = variables
        self.has_force = all(n in variables for n in OPTIONAL_OUTPUTS)
        return variables

    def _logger2(self, env, instance_name, status, category, message):
        self._log.append(f"[{status}] {message.decode('utf-8', 'replace') if message else ''}")

    def _logger3(self, env, status, category, message):
        self._log.append(f"[{status}] {message.decode('utf-8', 'replace') if message else ''}")

    def _instantiate2(self, md, instance_name):
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            FMU2Slave,
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy.logging import addLoggerProxy

        with _CHDIR_IN_FMPY:
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzipdir,
                            modelIdentifier=md.coSimulation.modelIdentifier,
                            instanceName=instance_name)
        self._fmu = fmu
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._logger2)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(cb))
        self._callbacks = cb
        try:
            fmu.instantiate(callbacks=cb)
        except Exception as e:
            raise FMUError(f"{self.path}: fmi2Instantiate failed: {self._log_text()}") from e
        self._fn = _bind(fmu.dll, "fmi2")
        self._c = ctypes.c_void_p(fmu.component)

    def _instantiate3(self, md, instance_name):
        from fmpy.fmi3 import FMU3Slave

        with _CHDIR_IN_FMPY:
            fmu = FMU3Slave(guid=md.guid, unzipDirectory=self._unzipdir,
                            modelIdentifier=md.coSimulation.modelIdentifier,
                            instanceName=instance_name)
        self._fmu = fmu
        try:
            fmu.instantiate(logMessage=self._logger3)
        except Exception as e:
            raise FMUError(f"{self.path}: fmi3InstantiateCoSimulation failed: "
                           f"{self._log_text()}") from e
        self._fn = _bind(fmu.dll, "fmi3")
        self._c = ctypes.c_void_p(fmu.component)

    def _bind_hot_path(self, variables, has_force):
        vr_t = ctypes.c_uint32
        self._in_vr = (vr_t * 4)(*(variables[n].valueReference for n in REQUIRED_INPUTS))
        self._in_buf = (ctypes.c_double * 4)()
        self._enc_vr = (vr_t * 2)(variables["enc_x"].valueReference,
                                  variables["enc_y"].valueReference)
        self._enc_buf = (ctypes.c_int32 * 2)()
        real_out = ["x", "y", "vx", "vy"] + (list(OPTIONAL_OUTPUTS) if has_force else [])
        self._out_vr = (vr_t * len(real_out))(*(variables[n].valueReference for n in real_out))
        self._out_n = len(real_out)
        self._out_buf = (ctypes.c_double * 6)()  # force stays 0.0 if the FMU has none
        if self.fmi_version == "2.0":
            self._set_real = self._fn["fmi2SetReal"]
            self._get_real = self._fn["fmi2GetReal"]
            self._get_int = self._fn["fmi2GetInteger"]
            self._do_step = self._fn["fmi2DoStep"]
        else:
            self._set_real = self._fn["fmi3SetFloat64"]
            self._get_real = self._fn["fmi3GetFloat64"]
            self._get_int = self._fn["fmi3GetInt32"]
            self._do_step = self._fn["fmi3DoStep"]
            self._ev = ctypes.c_bool()
            self._term = ctypes.c_bool()
            self._early = ctypes.c_bool()
            self._last = ctypes.c_double()
            self._step_refs = (ctypes.byref(self._ev), ctypes.byref(self._term),
                               ctypes.byref(self._early), ctypes.byref(self._last))
            # FMI 3 signatures differ: bind the FMI 3 hot-path variants per instance
            self.set_inputs = self._set_inputs3
            self.do_step = self._do_step3
            self.read = self._read3

    def _initialize(self) -> None:
        """Initialization mode, entered and left: the instance is then ready to step."""
        if self.fmi_version == "2.0":
            self._check("fmi2EnterInitializationMode",
                        self._fn["fmi2EnterInitializationMode"](self._c))
            self._initialized = True
            self._check("fmi2ExitInitializationMode",
                        self._fn["fmi2ExitInitializationMode"](self._c))
        else:
            self._check("fmi3EnterInitializationMode",
                        self._fn["fmi3EnterInitializationMode"](
                            self._c, False, 0.0, self.time, False, 0.0))
            self._initialized = True
            self._check("fmi3ExitInitializationMode",
                        self._fn["fmi3ExitInitializationMode"](self._c))

    def restart(self, parameters: dict[str, float] | None = None, start_time: float = 0.0) -> None:
        """The instance as a new one with these parameters would be (fmi2Reset / fmi3Reset, then
        initialized again), without extracting and loading the FMU again: a campaign's worker
        runs case after case on one instance."""
        if self._closed_flag:
            _closed()
        parameters = dict(parameters or {})
        for name in parameters:
            self._parameter_variable(name)
        reset = "fmi2Reset" if self.fmi_version == "2.0" else "fmi3Reset"
        if reset not in self._fn:
            raise FMUError(f"{self.path}: the FMU's library has no {reset}")
        self._check(reset, self._fn[reset](self._c))
        self._in_step = self._initialized = False
        self.time = float(start_time)
        self._start(parameters)

    def _start(self, parameters: dict[str, float]) -> None:
        """From instantiated to step mode: the experiment's start (FMI 2), the parameters, then
        initialization mode entered and left."""
        if self.fmi_version == "2.0":
            self._check("fmi2SetupExperiment",
                        self._fn["fmi2SetupExperiment"](self._c, 0, 0.0, self.time, 0, 0.0))
        for name, value in parameters.items():
            self.set_parameter(name, value)
        self._initialize()
        self._in_step = True

    def _log_text(self) -> str:
        return "; ".join(self._log) if self._log else "(no log message)"

    def _check(self, fname: str, status: int) -> None:
        if status > 1:
            raise FMUError(f"{self.path}: {fname} failed with status {status}: {self._log_text()}")

    def check_status(self, what: str, status: int) -> None:
        """FMUError naming the FMU, `what` was called and the FMU's log, for a status C code got
        from one of its FMI functions (> 1: an error)."""
        self._check(what, status)

    def _parameter_variable(self, name: str):
        v = self._variables.get(name)
        if v is None:
            raise FMUError(f"{self.path}: unknown parameter {name!r}")
        if v.causality != "parameter":
            raise FMUError(f"{self.path}: variable {name!r} is not a parameter "
                           f"(causality={v.causality})")
        return v

    # --------------------------------------------------------------- hot path (FMI 2)

    def set_inputs(self, u_x: float, u_y: float, d_x: float, d_y: float) -> None:
        """Set the motor commands and disturbances [V]."""
        b = self._in_buf
        b[0] = u_x
        b[1] = u_y
        b[2] = d_x
        b[3] = d_y
        if self._set_real(self._c, self._in_vr, 4, b) > 1:
            self._check("fmi2SetReal(u_x, u_y, d_x, d_y)", 3)

    def do_step(self, dt: float) -> None:
        """Advance the plant by ``dt`` seconds from the current ``time``."""
        if self._do_step(self._c, self.time, dt, 1) > 1:
            self._check(f"fmi2DoStep(t={self.time!r}, dt={dt!r})", 3)
        self.time += dt

    def read(self) -> tuple[int, int, float, float, float, float, float, float]:
        """Return (enc_x, enc_y, x, y, vx, vy, force_x, force_y)."""
        e = self._enc_buf
        r = self._out_buf
        if self._get_int(self._c, self._enc_vr, 2, e) > 1 or \
                self._get_real(self._c, self._out_vr, self._out_n, r) > 1:
            self._check("fmi2GetInteger/fmi2GetReal(outputs)", 3)
        return e[0], e[1], r[0], r[1], r[2], r[3], r[4], r[5]

    # --------------------------------------------------------------- hot path (FMI 3)

    def _set_inputs3(self, u_x: float, u_y: float, d_x: float, d_y: float) -> None:
        b = self._in_buf
        b[0] = u_x
        b[1] = u_y
        b[2] = d_x
        b[3] = d_y
        if self._set_real(self._c, self._in_vr, 4, b, 4) > 1:
            self._check("fmi3SetFloat64(u_x, u_y, d_x, d_y)", 3)

    def _do_step3(self, dt: float) -> None:
        s = self._step_refs
        if self._do_step(self._c, self.time, dt, True, s[0], s[1], s[2], s[3]) > 1:
            self._check(f"fmi3DoStep(t={self.time!r}, dt={dt!r})", 3)
        self.time += dt

    def _read3(self) -> tuple[int, int, float, float, float, float, float, float]:
        e = self._enc_buf
        r = self._out_buf
        n = self._out_n
        if self._get_int(self._c, self._enc_vr, 2, e, 2) > 1 or \
                self._get_real(self._c, self._out_vr, n, r, n) > 1:
            self._check("fmi3GetInt32/fmi3GetFloat64(outputs)", 3)
        return e[0], e[1], r[0], r[1], r[2], r[3], r[4], r[5]

    def c_hot_path(self) -> dict | None:
        """What C code needs to run the hot path itself (plant_fmu.native): the component, the
        FMI functions' addresses (by their FMI 2 roles) and the value references, as this runner
        calls them; None once closed."""
        if self._closed_flag:
            return None
        if self.fmi_version == "2.0":
            names = {"SetReal": "fmi2SetReal", "GetReal": "fmi2GetReal", "GetInteger": "fmi2GetInteger",
                     "DoStep": "fmi2DoStep"}
        else:
            names = {"SetReal": "fmi3SetFloat64", "GetReal": "fmi3GetFloat64", "GetInteger": "fmi3GetInt32",
                     "DoStep": "fmi3DoStep"}
        fn = {role: ctypes.cast(self._fn[name], ctypes.c_void_p).value for role, name in names.items()}
        return {"component": self._c.value, "functions": fn, "vr_in": list(self._in_vr),
                "vr_enc": list(self._enc_vr), "vr_out": list(self._out_vr), "n_out": self._out_n,
                "fmi3": self.fmi_version != "2.0"}

    # ------------------------------------------------------------------ parameters

    def set_parameter(self, name: str, value: float) -> None:
        """Set a parameter; in step mode only tunable parameters are accepted."""
        if self._closed_flag:
            _closed()
        v = self._parameter_variable(name)
        if self._in_step and v.variability != "tunable":
            raise FMUError(f"{self.path}: parameter {name!r} is {v.variability}, "
                           f"not tunable: it cannot be changed during the simulation")
        vr = (ctypes.c_uint32 * 1)(v.valueReference)
        v2 = self.fmi_version == "2.0"
        if v.type in _REAL_TYPES:
            buf, fname = (ctypes.c_double * 1)(float(value)), ("fmi2SetReal" if v2 else "fmi3SetFloat64")
        elif v.type in ("Integer", "Int32", "Enumeration") and (v2 or v.type != "Enumeration"):
            buf, fname = (ctypes.c_int32 * 1)(int(value)), ("fmi2SetInteger" if v2 else "fmi3SetInt32")
        elif v.type == "Boolean":
            buf = (ctypes.c_int32 * 1)(int(bool(value))) if v2 else (ctypes.c_bool * 1)(bool(value))
            fname = "fmi2SetBoolean" if v2 else "fmi3SetBoolean"
        else:
            raise FMUError(f"{self.path}: parameter {name!r} has unsupported type {v.type}")
        f = self._fn[fname]
        status = f(self._c, vr, 1, buf) if v2 else f(self._c, vr, 1, buf, 1)
        if status > 1:
            raise FMUError(f"{self.path}: setting parameter {name!r} = {value!r} failed: "
                           f"{self._log_text()}")

    def get_real(self, name: str) -> float:
        """Read any Real/Float64 variable by name (not for the hot path)."""
        v = self._variables.get(name)
        if v is None or v.type not in _REAL_TYPES:
            raise FMUError(f"{self.path}: no Real variable {name!r}")
        vr = (ctypes.c_uint32 * 1)(v.valueReference)
        buf = (ctypes.c_double * 1)()
        if self.fmi_version == "2.0":
            self._check(f"fmi2GetReal({name})", self._fn["fmi2GetReal"](self._c, vr, 1, buf))
        else:
            self._check(f"fmi3GetFloat64({name})",
                        self._fn["fmi3GetFloat64"](self._c, vr, 1, buf, 1))
        return buf[0]

    # ----------------------------------------------------------------------- close

    @property
    def unzip_dir(self) -> Path | None:
        """Where the FMU is extracted while this instance is open, None once closed: close()
        deletes it, and a test checks that it does."""
        return Path(self._unzipdir) if self._unzipdir is not None else None

    def close(self) -> None:
        """Terminate, free the instance, unload and delete the extracted FMU (idempotent)."""
        if self._closed_flag:
            return
        self._closed_flag = True
        fmu = self._fmu
        self._fmu = None
        # make any later hot-path call fail cleanly instead of calling unloaded code
        self._set_real = self._get_real = self._get_int = self._do_step = _closed
        try:
            # best effort: whatever fmpy raises, the rest of the cleanup still runs
            if fmu is not None and fmu.component:
                if self._initialized:
                    with contextlib.suppress(Exception):
                        fmu.terminate()
                with contextlib.suppress(Exception):
                    fmu.freeInstance()  # also unloads the shared library
            elif fmu is not None:
                with contextlib.suppress(Exception):
                    fmu.freeLibrary()
        finally:
            self._fn = {}
            self._in_step = False
            if self._unzipdir is not None:
                shutil.rmtree(self._unzipdir, ignore_errors=True)
                self._unzipdir = None

    def __enter__(self) -> GantryFMU:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return f"GantryFMU({str(self.path)!r}, fmi_version={self.fmi_version!r}, time={self.time!r})"
