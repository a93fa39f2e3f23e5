# training/: dataset generation (the synthetic workspace renderer), object pasting and MAE
# training (libtorch), and the `anomnovic-train` tool. May use everything; nothing on the
# runtime's frame path depends on it.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)

# OpenCV + Eigen only: object pool, renderer, pasting augmentation, the localizer score's
# logistic fit.
add_library(anomnovic_workspace STATIC
  src/object_pool.cpp
  src/augment.cpp
  src/camera.cpp
  src/workspace.cpp
  src/logistic_fit.cpp
)
target_include_directories(anomnovic_workspace PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(anomnovic_workspace SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(anomnovic_workspace PUBLIC anomnovic::runtime ${OpenCV_LIBS} Eigen3::Eigen
  PRIVATE nlohmann_json::nlohmann_json)
target_compile_options(anomnovic_workspace PRIVATE ${ANOMNOVIC_WARNINGS})

# XGBoost (libxgboost-dev): the localizer's learned pool score (boosted trees). Found by hand:
# Debian's xgboost-config.cmake also imports the `xgboost` command-line tool, which that package
# does not ship.
find_path(ANOMNOVIC_XGBOOST_INCLUDE xgboost/c_api.h)
find_library(ANOMNOVIC_XGBOOST_LIBRARY xgboost)
if(NOT ANOMNOVIC_XGBOOST_INCLUDE OR NOT ANOMNOVIC_XGBOOST_LIBRARY)
  message(FATAL_ERROR "anomnovic-train needs XGBoost's C API (tools/install-deps.sh: "
    "libxgboost-dev): include='${ANOMNOVIC_XGBOOST_INCLUDE}' "
    "library='${ANOMNOVIC_XGBOOST_LIBRARY}'")
endif()
add_library(anomnovic_tree_fit STATIC src/tree_fit.cpp)
target_include_directories(anomnovic_tree_fit PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(anomnovic_tree_fit SYSTEM PRIVATE ${ANOMNOVIC_XGBOOST_INCLUDE})
target_link_libraries(anomnovic_tree_fit PUBLIC anomnovic::component
  PRIVATE ${ANOMNOVIC_XGBOOST_LIBRARY} nlohmann_json::nlohmann_json)
target_compile_options(anomnovic_tree_fit PRIVATE ${ANOMNOVIC_WARNINGS})

set(_train_sources src/main.cpp src/workspace_command.cpp src/localize_command.cpp)
if(ANOMNOVIC_WITH_TORCH)
  # libtorch MAE (facebookresearch names): training, the golden tests' reference, the bench's
  # libtorch baseline.
  add_library(anomnovic_torch_mae STATIC src/torch_mae.cpp)
  target_include_directories(anomnovic_torch_mae PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(anomnovic_torch_mae PUBLIC anomnovic::runtime ${TORCH_LIBRARIES}
    PRIVATE nlohmann_json::nlohmann_json)
  target_compile_options(anomnovic_torch_mae PRIVATE ${ANOMNOVIC_WARNINGS})
  # libtorch CLIP image towers (open_clip and timm SigLIP): the tower golden tests' reference
  # and the bench's libtorch baseline.
  add_library(anomnovic_torch_clip STATIC src/torch_clip.cpp src/torch_novic.cpp)
  target_include_directories(anomnovic_torch_clip PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(anomnovic_torch_clip PUBLIC anomnovic::runtime ${TORCH_LIBRARIES}
    PRIVATE nlohmann_json::nlohmann_json)
  target_compile_options(anomnovic_torch_clip PRIVATE ${ANOMNOVIC_WARNINGS})
  # The training loop, loss and schedules (`anomnovic-train mae`).
  add_library(anomnovic_mae_train STATIC src/mae_train.cpp src/mae_command.cpp)
  target_link_libraries(anomnovic_mae_train PUBLIC anomnovic_torch_mae anomnovic_workspace
    PRIVATE CLI11::CLI11 nlohmann_json::nlohmann_json)
  target_compile_options(anomnovic_mae_train PRIVATE ${ANOMNOVIC_WARNINGS})
  # The demo NOVIC classifier (`anomnovic-train classifier`, `classifier-eval`).
  add_library(anomnovic_classifier_train STATIC src/classifier_train.cpp
    src/classifier_command.cpp)
  target_link_libraries(anomnovic_classifier_train PUBLIC anomnovic_torch_clip anomnovic_workspace
    anomnovic::component PRIVATE CLI11::CLI11 nlohmann_json::nlohmann_json)
  target_compile_options(anomnovic_classifier_train PRIVATE ${ANOMNOVIC_WARNINGS})
endif()

add_executable(anomnovic-train ${_train_sources})
target_link_libraries(anomnovic-train PRIVATE anomnovic_workspace anomnovic_tree_fit
  anomnovic::component CLI11::CLI11
  nlohmann_json::nlohmann_json)
target_compile_options(anomnovic-train PRIVATE ${ANOMNOVIC_WARNINGS})
if(ANOMNOVIC_WITH_TORCH)
  target_compile_definitions(anomnovic-train PRIVATE ANOMNOVIC_TRAIN_WITH_TORCH=1)
  target_link_libraries(anomnovic-train PRIVATE anomnovic_mae_train anomnovic_classifier_train)
endif()
