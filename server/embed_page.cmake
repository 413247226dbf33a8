# Writes OUT, a C++ file defining hvr::server::kViewerPage as the text of IN (the viewer page).
file(READ "${IN}" text)
string(FIND "${text}" ")hvrpage\"" clash)
if(NOT clash EQUAL -1)
  message(FATAL_ERROR "${IN} contains the raw-string delimiter )hvrpage\"")
endif()
file(WRITE "${OUT}.tmp" "// Generated from server/viewer/index.html by server/embed_page.cmake; do not edit.\nnamespace hvr::server {\nextern const char* const kViewerPage;\nconst char* const kViewerPage = R\"hvrpage(${text})hvrpage\";\n}  // namespace hvr::server\n")
file(RENAME "${OUT}.tmp" "${OUT}")
