#include "core/formats/torch_checkpoint.h"

#include "core/base/error.h"
#include "core/formats/zip_reader.h"

namespace hvr {

PyRef loadTorchCheckpointBytes(std::vector<uint8_t> bytes, const std::string& name) {
  if (bytes.size() >= 2 && bytes[0] == 0x80 && bytes[1] <= 5)
    fail(name,
         ": this is a legacy (pre-1.6, non-zip) torch.save file; re-save it with a newer PyTorch: "
         "torch.save(torch.load(path, map_location='cpu'), path) (the default since 1.6 writes the "
         "zip format)");
  if (!looksLikeZip(bytes.data(), bytes.size()))
    fail(name, ": not a PyTorch zip checkpoint (no zip signature)");
  ZipReader zip(std::move(bytes), name);
  const ZipEntry* pkl = nullptr;
  for (auto& e : zip.entries()) {
    auto slash = e.name.find('/');
    if (slash != std::string::npos && e.name.substr(slash) == "/data.pkl" &&
        e.name.find('/', slash + 1) == std::string::npos)
      pkl = &e;
  }
  if (!pkl) fail(name, ": archive has no <name>/data.pkl member");
  const std::string root = pkl->name.substr(0, pkl->name.find('/'));
  auto data = zip.read(*pkl);
  PickleOptions opt;
  opt.loadStorage = [&](const std::string& key, DType, int64_t) {
    if (key.find('/') != std::string::npos || key.find("..") != std::string::npos)
      fail(name, ": storage key '", key, "' is not a plain name");
    const ZipEntry* e = zip.find(root + "/data/" + key);
    if (!e)
      fail(name, ": storage '", key, "' is missing from the archive (", root, "/data/", key, ")");
    return zip.read(*e);
  };
  return loadPickle(data.data(), data.size(), opt, name);
}

PyRef loadTorchCheckpoint(const std::string& path) {
  return loadTorchCheckpointBytes(readFileBytes(path), path);
}

TensorFile stateDictToTensorFile(const PyRef& dict, const std::string& what,
                                 const std::string& prefix) {
  if (!dict || dict->kind != PyObj::Dict)
    fail(what, ": expected a state_dict (a dict of tensors), found ",
         dict ? dict->kindName() : "nothing");
  TensorFile f;
  for (size_t i = 0; i + 1 < dict->items.size(); i += 2) {
    const PyRef& k = dict->items[i];
    const PyRef& v = dict->items[i + 1];
    if (k->kind != PyObj::Str || v->kind != PyObj::TensorK) continue;
    if (!prefix.empty() && k->s.rfind(prefix, 0) != 0) continue;
    f.tensors[k->s.substr(prefix.size())] = *v->tensor;
  }
  return f;
}

}  // namespace hvr
