"""tf2_msgs built as rosidl_generate_interfaces builds it, from the rosidl generators the ROS 2 wheels install.

No tf2_msgs wheel exists, and the wheels bring no ament_cmake, so this does by hand what its CMake would:
the .msg translated to .idl (rosidl_adapter), the type description and its RIHS01 hash
(rosidl_generator_type_description), the C structs, the C type support dispatch, the Fast DDS and
introspection type supports and the Python module (rosidl_generator_py), each generator called through
its rosidl_cli extension class (the `rosidl` command itself stops at the duplicate entry points the
wheels register). The result is laid out as the ros-geometry-msgs wheel is: the C libraries in
<prefix>/lib (found through LD_LIBRARY_PATH, which ros_wheels_bootstrapper sets to it; rosidl_typesupport_c
opens the per-middleware libraries by name there), the Python package and its extension modules in
site-packages, the interface files and the ament index in <prefix>/share.
"""

import os
import pathlib
import shutil
import sys
import sysconfig

import numpy
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

PKG = "tf2_msgs"
MESSAGES = ["TFMessage"]
DEPENDENCIES = ["geometry_msgs", "std_msgs", "builtin_interfaces"]  # every package its messages nest
HERE = pathlib.Path(__file__).resolve().parent
PREFIX = pathlib.Path(sys.prefix)  # the environment the ROS 2 wheels are installed in
OUT = HERE / "build" / "rosidl"  # generated sources, then the compiled libraries in OUT/lib
TYPESUPPORTS = ["rosidl_typesupport_fastrtps_c", "rosidl_typesupport_introspection_c"]
# the generators find their templates through the ament index
os.environ.setdefault("AMENT_PREFIX_PATH", str(PREFIX))


def snake(name: str) -> str:
    """The generators' file stem for a message name (TFMessage -> tf_message)."""
    from rosidl_pycommon import convert_camel_case_to_lower

    return convert_camel_case_to_lower(name)


def generate() -> None:
    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_generator_c.cli import GenerateC
    from rosidl_generator_py.cli import GeneratePython
    from rosidl_generator_type_description.cli import HashTypeDescription
    from rosidl_typesupport_c.cli import GenerateCTypesupport
    from rosidl_typesupport_fastrtps_c.cli import GenerateFastRTPSCTypesupport
    from rosidl_typesupport_introspection_c.cli import GenerateIntrospectionCTypesupport

    shutil.rmtree(OUT, ignore_errors=True)
    idl_dir = OUT / "idl"
    for name in MESSAGES:
        convert_msg_to_idl(HERE, PKG, pathlib.Path("msg") / f"{name}.msg", idl_dir / "msg")
    idls = [f"{idl_dir}:msg/{name}.idl" for name in MESSAGES]
    includes = [str(PREFIX / "share")]  # the dependencies' .idl and type description .json files
    # each generator writes under <its dir>/tf2_msgs, so that "tf2_msgs/msg/..." includes resolve
    descriptions = HashTypeDescription("type_description").generate_type_hashes(
        PKG, idls, includes, OUT / "type_description" / PKG)
    GenerateC("c").generate(PKG, idls, includes, OUT / "rosidl_generator_c" / PKG,
                            type_description_files=descriptions)
    GenerateCTypesupport("c", typesupport_implementations=TYPESUPPORTS).generate(
        PKG, idls, includes, OUT / "rosidl_typesupport_c" / PKG)
    GenerateFastRTPSCTypesupport("fastrtps_c").generate(PKG, idls, includes, OUT / "rosidl_typesupport_fastrtps_c" / PKG)
    GenerateIntrospectionCTypesupport("introspection_c").generate(
        PKG, idls, includes, OUT / "rosidl_typesupport_introspection_c" / PKG)
    GeneratePython("py", typesupport_implementations=["rosidl_typesupport_c", *TYPESUPPORTS]).generate(
        PKG, idls, includes, OUT / "rosidl_generator_py" / PKG)
    # the ament index entries: the package exists, and which interfaces it has (`ros2 interface list` reads them)
    for resource, content in (("packages", ""), ("rosidl_interfaces", "".join(
            f"msg/{name}.{ext}\n" for name in MESSAGES for ext in ("idl", "msg")))):
        (OUT / "index" / resource).mkdir(parents=True)
        (OUT / "index" / resource / PKG).write_text(content)


def sources(generator: str, pattern: str) -> list[str]:
    return sorted(str(p) for p in (OUT / generator / PKG).glob(pattern))


class BuildRosidl(build_ext):
    """Generates the sources, links the C libraries the extension modules need, then builds those modules."""

    def run(self) -> None:
        generate()
        # the ROS packages' headers sit in include/<package>/ (the colcon layout), Fast CDR's in include/
        self.include_dirs = [str(PREFIX / "include"),
                             *sorted(str(p) for p in (PREFIX / "include").iterdir() if p.is_dir()),
                             *(str(OUT / g) for g in ("rosidl_generator_c", "rosidl_typesupport_fastrtps_c",
                                                      "rosidl_typesupport_introspection_c")),
                             sysconfig.get_paths()["include"], numpy.get_include()]
        self.library_dirs = [str(OUT / "lib"), str(PREFIX / "lib")]
        self.compiler_setup()
        deps = lambda suffix: [f"{d}__{suffix}" for d in DEPENDENCIES]
        c = f"{PKG}__rosidl_generator_c"
        self.library("rosidl_generator_c", "msg/detail/*.c", "ROSIDL_GENERATOR_C_BUILDING_DLL",
                     [*deps("rosidl_generator_c"), "rosidl_runtime_c", "rcutils"])
        self.library("rosidl_typesupport_fastrtps_c", "msg/detail/*.cpp", "ROSIDL_TYPESUPPORT_FASTRTPS_C_BUILDING_DLL",
                     [c, *deps("rosidl_typesupport_fastrtps_c"), *deps("rosidl_generator_c"),
                      "rosidl_typesupport_fastrtps_c", "rosidl_typesupport_fastrtps_cpp", "rosidl_dynamic_typesupport",
                      "rmw", "fastcdr", "rosidl_runtime_c", "rcutils"])
        self.library("rosidl_typesupport_introspection_c", "msg/detail/*.c",
                     "ROSIDL_TYPESUPPORT_INTROSPECTION_C_BUILDING_DLL",
                     [c, *deps("rosidl_typesupport_introspection_c"), "rosidl_typesupport_introspection_c"])
        self.library("rosidl_typesupport_c", "msg/*.cpp", "ROSIDL_TYPESUPPORT_C_BUILDING_DLL",
                     [c, *deps("rosidl_typesupport_c"), "rosidl_typesupport_c", "rosidl_runtime_c", "rcutils"])
        self.library("rosidl_generator_py", "msg/*_s.c", None,
                     [c, f"{PKG}__rosidl_typesupport_c", *deps("rosidl_generator_py"), *deps("rosidl_generator_c"),
                      "rosidl_runtime_c", "rcutils"])
        for ext in self.extensions:
            ts = ext.name.rsplit("__", 1)[1]
            ext.sources = sources("rosidl_generator_py", f"_{PKG}_s.ep.{ts}.c")
            ext.libraries = [f"{PKG}__rosidl_generator_py", f"{PKG}__{ts}", c, "rosidl_runtime_c", "rcutils"]
        super().run()
        package = pathlib.Path(self.build_lib) / PKG
        shutil.copytree(OUT / "rosidl_generator_py" / PKG / "msg", package / "msg",
                        ignore=shutil.ignore_patterns("*.c"), dirs_exist_ok=True)
        (package / "__init__.py").touch()

    def compiler_setup(self) -> None:
        """A compiler of its own for the plain shared libraries (build_ext makes its own only in run())."""
        from distutils.ccompiler import new_compiler  # setuptools' distutils
        from distutils.sysconfig import customize_compiler

        self.shared = new_compiler()
        customize_compiler(self.shared)

    def library(self, generator: str, pattern: str, export: str | None, libraries: list[str]) -> None:
        """lib<PKG>__<generator>.so from that generator's sources, into OUT/lib (the wheel's <prefix>/lib)."""
        srcs = sources(generator, pattern)
        is_cpp = srcs[0].endswith(".cpp")
        objects = self.shared.compile(
            srcs, output_dir=str(OUT / "obj" / generator), include_dirs=self.include_dirs,
            macros=[(f"{export}_{PKG}", None)] if export else [],
            extra_preargs=["-std=c++17" if is_cpp else "-std=c11"])  # the rest: Python's flags (-fPIC, -O3)
        self.shared.link_shared_object(
            objects, str(OUT / "lib" / f"lib{PKG}__{generator}.so"), libraries=libraries,
            library_dirs=self.library_dirs, target_lang="c++" if is_cpp else "c")


def share_files() -> list[tuple[str, list[str]]]:
    """The interface files, package.xml and ament index entries ros-geometry-msgs installs for its package."""
    index = "share/ament_index/resource_index"
    return [
        ("lib", [str(OUT / "lib" / f"lib{PKG}__{g}.so") for g in (
            "rosidl_generator_c", "rosidl_typesupport_c", "rosidl_typesupport_fastrtps_c",
            "rosidl_typesupport_introspection_c", "rosidl_generator_py")]),
        (f"share/{PKG}", [str(HERE / "package.xml")]),
        (f"share/{PKG}/msg", [*(str(HERE / "msg" / f"{n}.msg") for n in MESSAGES),
                              *(str(OUT / "idl" / "msg" / f"{n}.idl") for n in MESSAGES),
                              *(str(OUT / "type_description" / PKG / "msg" / f"{n}.json") for n in MESSAGES)]),
        (f"{index}/rosidl_interfaces", [str(OUT / "index" / "rosidl_interfaces" / PKG)]),
        (f"{index}/packages", [str(OUT / "index" / "packages" / PKG)]),
    ]


setup(
    ext_modules=[Extension(f"{PKG}.{PKG}_s__{ts}", sources=[]) for ts in ["rosidl_typesupport_c", *TYPESUPPORTS]],
    cmdclass={"build_ext": BuildRosidl},
    data_files=share_files(),
)
