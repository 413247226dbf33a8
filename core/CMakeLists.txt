# core/: one static library per folder, each linking only the layers below it (docs/architecture.md):
#
#   base      errors, tensors, Eigen aliases, random numbers, timing, version, asset paths
#   formats   safetensors, zip, pickle, torch checkpoints, npy (+ tinygltf)        -> base
#   geometry  pinhole camera, Embree meshes, mesh queries (normals, inside, AO)    -> base
#   hand      the MANO-layout hand model, MANO-HD, pose files                      -> formats, geometry
#   image     EXR / PNG / JPEG files, image metrics                                -> geometry
#   avatar    the avatar file (networks, hand, calibration)                        -> hand, formats
#   import    glTF hands, MANO pickles, the official checkpoints                   -> avatar
#   render    frame state and cache, the neural renderer's stages, the Embree
#             proxy shell, the mesh preview, mesh export                           -> avatar, image
#   data      training data: InterHand2.6M layout, the synthetic video             -> render
#
# hvr_core is all of them, for the layers above core/ (proto, server, client, tests).
foreach(part base formats geometry hand image avatar import render data)
  add_subdirectory(${part})
endforeach()
add_library(hvr_core INTERFACE)
target_link_libraries(hvr_core INTERFACE hvr_base hvr_formats hvr_geometry hvr_hand hvr_image hvr_avatar hvr_import hvr_render hvr_data)
