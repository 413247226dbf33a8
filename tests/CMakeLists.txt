find_package(GTest CONFIG REQUIRED)
find_package(Python3 COMPONENTS Interpreter)

add_executable(hvr_tests
  common/synthetic.cpp
  core/formats/test_safetensors.cpp
  core/hand/test_hand_model.cpp
  core/hand/test_mano_hd.cpp
  core/hand/test_default_hand.cpp
  core/render/test_mesh_render.cpp
  core/render/test_conformance.cpp
  core/data/test_interhand.cpp
  core/image/test_metrics.cpp
  core/data/test_train_data.cpp
  core/render/test_fast_paths.cpp
  kernels/test_kernels.cpp
  core/render/test_mesh_export.cpp
  server/test_fuzz_regressions.cpp
)
target_link_libraries(hvr_tests PRIVATE hvr_core GTest::gtest_main TBB::tbb PNG::PNG OpenEXR::OpenEXR)  # PNG / OpenEXR: test files written directly
target_compile_definitions(hvr_tests PRIVATE
  HVR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  HVR_BINARY_DIR="${PROJECT_BINARY_DIR}")
include(GoogleTest)
# ctest labels (README, "Tests"): unit = in-process tests of a few seconds at most, no fixtures;
# integration = the PyTorch/import/service suites, fixtures, CLI, docs and deploy scripts; slow = the
# ones that take 5 s or more on the 2-core box. `ctest -L unit` is the quick run while working.
set(HVR_SLOW_UNIT_TESTS
  Conformance.FastSamplingWithCalibratedShellAgainstReference
  Conformance.SeededSamplesAsCloseAsTheOriginalToItself
  Conformance.ReferenceFrameWithInjectedSamples
  FastSampling.CalibratedBoneMarginCostsLittleOnHeldOutPoses
  FastSampling.CalibratedShellMatchesReferenceOnTheDefaultAvatar
  FastSampling.GeometryShadedPixelsStayNearTheirOwnRays)
list(JOIN HVR_SLOW_UNIT_TESTS ":" HVR_SLOW_FILTER)
gtest_discover_tests(hvr_tests WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60
  TEST_FILTER "-${HVR_SLOW_FILTER}" PROPERTIES LABELS unit)
gtest_discover_tests(hvr_tests WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60
  TEST_FILTER "${HVR_SLOW_FILTER}" PROPERTIES LABELS slow)
# The dispatched kernels again with the ISA capped at AVX2 (oneDNN's AVX2 kernels, no native bf16).
add_test(NAME Gemm.paths_capped_at_avx2 COMMAND hvr_tests --gtest_filter=Gemm.*:FastSampling.*:PairOF.*)
set_tests_properties(Gemm.paths_capped_at_avx2 PROPERTIES ENVIRONMENT "HVR_ISA_MAX=avx2")

# Tests against the PyTorch reference: a fixture generated at test time (Debian python3-torch).
add_executable(hvr_tests_torch core/render/test_torch_reference.cpp)
target_link_libraries(hvr_tests_torch PRIVATE hvr_core GTest::gtest_main TBB::tbb)
target_compile_definitions(hvr_tests_torch PRIVATE HVR_SOURCE_DIR="${PROJECT_SOURCE_DIR}" HVR_BINARY_DIR="${PROJECT_BINARY_DIR}")
set(HVR_FIXTURES ${PROJECT_BINARY_DIR}/fixtures)
add_test(NAME fixture.hd_hand
  COMMAND hvr hd ${PROJECT_SOURCE_DIR}/assets/hands/webxr_right.hand.safetensors -o ${HVR_FIXTURES}/webxr_right_hd.hand.safetensors)
set_tests_properties(fixture.hd_hand PROPERTIES FIXTURES_SETUP hd_hand)
add_test(NAME fixture.avatar
  COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/fixtures/make_avatar_fixture.py
          ${HVR_FIXTURES}/webxr_right_hd.hand.safetensors ${HVR_FIXTURES}/avatar)
add_test(NAME fixture.mano_layer
  COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/fixtures/make_mano_layer_fixture.py
          ${PROJECT_SOURCE_DIR}/assets/hands/webxr_right.hand.safetensors ${HVR_FIXTURES}/mano_layer.json)
set_tests_properties(fixture.mano_layer PROPERTIES FIXTURES_SETUP mano_layer)
# (The avatar fixture requires the MANO-layer fixture so that hvr_tests_torch, whose tests can take one
# fixture name through gtest_discover_tests, gets both.)
set_tests_properties(fixture.avatar PROPERTIES FIXTURES_SETUP avatar FIXTURES_REQUIRED "hd_hand;mano_layer" TIMEOUT 900)
gtest_discover_tests(hvr_tests_torch WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60
  PROPERTIES FIXTURES_REQUIRED avatar LABELS integration)

# Import tests: torch / numpy / scipy fixtures written at test time.
add_executable(hvr_tests_import core/import/test_import.cpp)
target_link_libraries(hvr_tests_import PRIVATE hvr_core GTest::gtest_main TBB::tbb)
target_compile_definitions(hvr_tests_import PRIVATE HVR_SOURCE_DIR="${PROJECT_SOURCE_DIR}" HVR_BINARY_DIR="${PROJECT_BINARY_DIR}")
add_test(NAME fixture.import
  COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/fixtures/make_import_fixtures.py ${HVR_FIXTURES}/import 18514)
# OfficialImport reads the avatar fixture's latest.tar too. gtest_discover_tests cannot pass a list
# ("import;avatar" became FIXTURES_REQUIRED import plus a stray property), so the import fixture
# requires the avatar fixture and every test needing import gets both, in order.
set_tests_properties(fixture.import PROPERTIES FIXTURES_SETUP import FIXTURES_REQUIRED avatar TIMEOUT 300)
gtest_discover_tests(hvr_tests_import WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60
  PROPERTIES FIXTURES_REQUIRED import LABELS integration)

# Fuzz smoke test (when clang is present): builds the libFuzzer targets and fuzzes each for a short time.
find_program(HVR_CLANGXX clang++)
if(HVR_CLANGXX)
  add_test(NAME fuzz.smoke COMMAND bash ${PROJECT_SOURCE_DIR}/tools/fuzz.sh 10)
  set_tests_properties(fuzz.smoke PROPERTIES ENVIRONMENT "HVR_NO_SETUP=1;HVR_FUZZ_BUILD_DIR=${PROJECT_BINARY_DIR}/fuzz"
                       TIMEOUT 1200 RUN_SERIAL TRUE)
endif()

# A Python script test: /usr/bin/python3 tests/SCRIPT ARGS..., with its label, time limit, the fixtures
# it needs and (TOOLS) the Python tools package on PYTHONPATH.
function(hvr_script_test name script)
  cmake_parse_arguments(T "TOOLS" "LABEL;TIMEOUT" "FIXTURES;ARGS" ${ARGN})
  add_test(NAME ${name} COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/${script} ${T_ARGS})
  set_tests_properties(${name} PROPERTIES LABELS ${T_LABEL} TIMEOUT ${T_TIMEOUT})
  if(T_FIXTURES)
    set_tests_properties(${name} PROPERTIES FIXTURES_REQUIRED "${T_FIXTURES}")
  endif()
  if(T_TOOLS)
    set_tests_properties(${name} PROPERTIES ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/tools")
  endif()
endfunction()

# Service tests (in process, loopback) on the fixture avatar.
add_executable(hvr_tests_service server/test_service.cpp server/test_admission.cpp client/test_batch_job.cpp)
target_link_libraries(hvr_tests_service PRIVATE hvr_server_lib hvr_client_lib GTest::gtest_main Imath::Imath)
target_compile_definitions(hvr_tests_service PRIVATE HVR_SOURCE_DIR="${PROJECT_SOURCE_DIR}" HVR_BINARY_DIR="${PROJECT_BINARY_DIR}")
gtest_discover_tests(hvr_tests_service WORKING_DIRECTORY ${PROJECT_BINARY_DIR} DISCOVERY_TIMEOUT 60 PROPERTIES FIXTURES_REQUIRED avatar LABELS integration)
hvr_script_test(service.python_client service/test_python_client.py LABEL integration TIMEOUT 600 FIXTURES avatar
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors)
hvr_script_test(service.batch_two_servers_three_shards service/test_batch.py LABEL slow TIMEOUT 600 FIXTURES avatar import
                ARGS ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors ${HVR_FIXTURES}/import/MANO_RIGHT.pkl)
hvr_script_test(service.reliability_short service/test_reliability.py LABEL slow TIMEOUT 600 FIXTURES avatar
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors)
add_test(NAME viewer.browser COMMAND bash ${PROJECT_SOURCE_DIR}/tests/viewer/run.sh ${PROJECT_BINARY_DIR} ${PROJECT_SOURCE_DIR})
set_tests_properties(viewer.browser PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)
hvr_script_test(service.python_package service/test_python_package.py LABEL integration TIMEOUT 300 FIXTURES avatar
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors)
hvr_script_test(service.http_side_port service/test_http.py LABEL integration TIMEOUT 300 FIXTURES avatar
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors)

# The CLI's shipped defaults (default avatar and hand) against naming them.
add_test(NAME cli.defaults COMMAND bash ${PROJECT_SOURCE_DIR}/tests/cli/defaults.sh ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR})
# Flags never silently ignored (render conflicts, batch job fields, hvr info on other files).
add_test(NAME cli.flags COMMAND bash ${PROJECT_SOURCE_DIR}/tests/cli/flags.sh ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR})
# core/'s parts include only the parts their libraries link; no layer includes one above it.
add_test(NAME arch.layering COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/arch/layering.py ${PROJECT_SOURCE_DIR})
# The same layering on the built libraries' symbols (nm): a dependency no include shows is caught too.
add_test(NAME arch.link_layering COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/arch/layering.py ${PROJECT_SOURCE_DIR}
         --libs ${PROJECT_BINARY_DIR})
# The C++ style: clang-format --dry-run over the tree (.clang-format: Google, 100 columns).
add_test(NAME style.clang_format COMMAND bash ${PROJECT_SOURCE_DIR}/tests/arch/format.sh ${PROJECT_SOURCE_DIR})
# Every JSON example in README.md and docs/ parses.
add_test(NAME docs.json_examples COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/tests/cli/docs_json.py ${PROJECT_SOURCE_DIR})
# Deployment: kustomize overlays validated against the Kubernetes schemas, and a local simulation of
# the Indexed batch Job against servers on loopback.
add_test(NAME deploy.manifests COMMAND bash ${PROJECT_SOURCE_DIR}/tests/deploy/run_checks.sh ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR}/npm)
set_tests_properties(deploy.manifests PROPERTIES TIMEOUT 600)
hvr_script_test(deploy.simulate_indexed_job deploy/simulate_job.py LABEL slow TIMEOUT 600 FIXTURES avatar
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/avatar/avatar.safetensors)

# Training (python3-torch; the Python tools are one package, tools/hvrtools, found on PYTHONPATH):
# skinning-weight optimisation smoke run.
hvr_script_test(train.skinning_smoke train/test_skinning.py LABEL slow TIMEOUT 600 FIXTURES hd_hand TOOLS
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/webxr_right_hd.hand.safetensors)
# Avatar creation smoke run: synthetic video, PairOF on one pose, hvr prepare, SELF fit, export, render.
hvr_script_test(train.fit_smoke train/test_fit_smoke.py LABEL slow TIMEOUT 1800 FIXTURES hd_hand TOOLS
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR} ${HVR_FIXTURES}/webxr_right_hd.hand.safetensors)
# docs/real-data.md step by step on stand-ins built at test time: import mano, masks, fit, evaluate, both hands in a batch.
hvr_script_test(train.real_data_walkthrough train/test_real_data.py LABEL slow TIMEOUT 1200 TOOLS
                ARGS ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR})

# Labels of the tests added above (the discovered gtest suites carry theirs).
set_tests_properties(fixture.hd_hand fixture.avatar fixture.mano_layer fixture.import cli.defaults cli.flags docs.json_examples
                     deploy.manifests PROPERTIES LABELS integration)
set_tests_properties(Gemm.paths_capped_at_avx2 viewer.browser PROPERTIES LABELS slow)
set_tests_properties(arch.layering arch.link_layering style.clang_format PROPERTIES LABELS unit)
# The Python tools are one package (tools/hvrtools); the fixture scripts that import it find it on PYTHONPATH.
set_tests_properties(fixture.avatar fixture.mano_layer fixture.import PROPERTIES ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/tools")
if(TEST fuzz.smoke)
  set_tests_properties(fuzz.smoke PROPERTIES LABELS slow)
endif()
