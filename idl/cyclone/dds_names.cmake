# cmake -DIN=<ros.idl> -DOUT=<dds.idl> -P dds_names.cmake
# Rewrites one of our ROS 2 IDL files (module pkg::msg, struct Name) into the explicit DDS
# naming ROS 2 uses on the wire (module pkg::msg::dds_, struct Name_), which is what idlc needs
# to register "pkg::msg::dds_::Name_" (dds.md §3.1; fastddsgen does it with -typeros2).
# Includes "pkg/msg/Name.idl" become "pkg/msg/dds_/Name.idl", so idlc's headers
# ("pkg/msg/dds_/Name.h") do not collide with fastddsgen's ("pkg/msg/Name.h") on one include path.
# Comments are dropped first, so a name in a comment is not rewritten.
file(READ "${IN}" text)
string(REGEX REPLACE "//[^\n]*" "" text "${text}")
string(REGEX REPLACE "([a-z_]+)::msg::([A-Za-z0-9]+)" "\\1::msg::dds_::\\2_" text "${text}")
string(REGEX REPLACE "#include \"([a-z_]+)/msg/([A-Za-z0-9]+)\\.idl\""
  "#include \"\\1/msg/dds_/\\2.idl\"" text "${text}")
string(REGEX REPLACE "struct ([A-Za-z0-9]+) {" "struct \\1_ {" text "${text}")
string(REGEX REPLACE "module msg {" "module msg { module dds_ {" text "${text}")
string(REGEX REPLACE "};[ \t]*\n[ \t]*};[ \t]*\n#endif" "}; };\n};\n#endif" text "${text}")
string(FIND "${text}" "module dds_ {" has_module)
string(FIND "${text}" "}; };" has_close)
if(has_module EQUAL -1 OR has_close EQUAL -1)
  message(FATAL_ERROR "${IN}: expected 'module msg {' ... '};' '};' '#endif' (one package)")
endif()
file(WRITE "${OUT}" "// Generated from ${IN} by dds_names.cmake: do not edit.\n${text}")
