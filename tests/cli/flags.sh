#!/bin/bash
# No flag is silently ignored: `hvr render` refuses a flag that does not apply to the render asked for,
# naming it and the conflict; batch jobs refuse unknown fields (naming the nearest known one) and
# unknown sampling values, and a job whose output folder holds another job's frames; hvr info says
# what a non-asset file is. Usage: flags.sh SOURCE_DIR BINARY_DIR
set -uo pipefail
src=$(cd "$1" && pwd); bin=$2
hvr=$bin/client/hvr
t=$(mktemp -d); trap 'rm -rf "$t"' EXIT
fails=0
# refused ARGS... -- EXPECTED: the command fails and stderr holds EXPECTED.
refused() {
  local args=() expect
  while [ "$1" != "--" ]; do args+=("$1"); shift; done
  expect=$2
  if "$hvr" "${args[@]}" > "$t/out" 2> "$t/err"; then echo "FAIL: accepted: hvr ${args[*]}"; fails=$((fails + 1)); return; fi
  if ! grep -qF -- "$expect" "$t/err"; then echo "FAIL: hvr ${args[*]}: expected '$expect', got: $(cat "$t/err")"; fails=$((fails + 1)); return; fi
  echo "ok   hvr ${args[*]} -> $(head -c 150 "$t/err")"
}
echo '{"fx": 40, "fy": 40, "cx": 8, "cy": 8, "width": 16, "height": 16}' > "$t/cam.json"
refused render --camera "$t/cam.json" --size 32 --out "$t/a.exr" -- "--size applies to automatic framing only"
refused sequence --server 127.0.0.1:1 --avatar a --poses "$t/cam.json" --camera "$t/cam.json" --size 32 -- "--size applies to automatic framing only"
refused render --server 127.0.0.1:1 --avatar a --png "$t/a.png" -- "--png does not apply with --server"
refused render --server 127.0.0.1:1 --avatar a --threads 1 -- "--threads does not apply with --server"
refused render --server 127.0.0.1:1 --avatar a --compression zip -- "--compression does not apply with --server"
refused render --server 127.0.0.1:1 --avatar a --encoding png --out "$t/a.exr" -- "--encoding png conflicts with --out"
refused render --server 127.0.0.1:1 --avatar a --appearance app-1 --light-scale 2 -- "--light-scale conflicts with --appearance"
refused render --encoding zip --out "$t/a.exr" -- "--encoding applies to remote renders only"
refused render --mode mesh --sampling fast --out "$t/a.exr" -- "--sampling applies to --mode neural only"
refused render --hd-levels 1 --out "$t/a.exr" -- "--hd-levels applies to --mode mesh"
refused render --sampling reference --samples 32 --out "$t/a.exr" -- "--samples applies to --sampling fast only"
# Batch jobs: fields by name.
pose='{"hand_pose": [0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0]}'
echo "{\"avatar\": \"$src/assets/avatars/default_right.avatar.safetensors\", \"poses\": [$pose], \"sampeling\": \"fast\", \"size\": 16}" > "$t/typo.json"
refused batch "$t/typo.json" -- "unknown field \"sampeling\" (did you mean 'sampling'?)"
echo "{\"avatar\": \"$src/assets/avatars/default_right.avatar.safetensors\", \"poses\": [$pose], \"scale\": 10}" > "$t/scale.json"
refused batch "$t/scale.json" -- "unknown field \"scale\""
echo "{\"avatar\": \"$src/assets/avatars/default_right.avatar.safetensors\", \"poses\": [$pose], \"sampling\": \"fsat\"}" > "$t/bad.json"
refused batch "$t/bad.json" -- "\"sampling\" is \"fsat\", expected one of fast, reference"
# hvr info: what a file is.
refused info "$t/cam.json" -- "not a safetensors asset, EXR, PNG, JPEG or PyTorch checkpoint (JSON text"
"$hvr" render --size 16 --out "$t/f.exr" > /dev/null || { echo "FAIL: render"; exit 1; }
if "$hvr" info "$t/f.exr" > "$t/info.txt" && grep -q "OpenEXR image 16x16" "$t/info.txt" && grep -q "hvr/avatar *default_right" "$t/info.txt"; then
  echo "ok   hvr info on an EXR: $(head -1 "$t/info.txt")"
else
  echo "FAIL: hvr info on an EXR: $(cat "$t/info.txt")"; fails=$((fails + 1))
fi
# Progress in a log (stderr not a terminal): plain lines, no carriage returns.
echo "{\"avatar\": \"$src/assets/avatars/default_right.avatar.safetensors\", \"poses\": [$pose, $pose], \"size\": 16, \"output_dir\": \"$t/job\"}" > "$t/job.json"
if "$hvr" batch "$t/job.json" > "$t/batch.out" 2> "$t/batch.err" && grep -q "hvr batch: frames: 2/2" "$t/batch.err" && ! grep -q $'\r' "$t/batch.err"; then
  echo "ok   hvr batch progress in a log: $(grep -c . "$t/batch.err") plain line(s), no carriage return"
else
  echo "FAIL: hvr batch progress in a log: $(cat -A "$t/batch.err" | head -5)"; fails=$((fails + 1))
fi
# A job's output folder holds one job's frames: a shipped avatar by name renders the same frames (the
# rerun resumes: nothing to render); another job there is refused, the frames left as they were.
echo "{\"avatar\": \"default_right\", \"poses\": [$pose, $pose], \"size\": 16, \"output_dir\": \"$t/job\"}" > "$t/byname.json"
before=$(cksum < "$t/job/frame_000000.exr")
if "$hvr" batch "$t/byname.json" > /dev/null 2> "$t/byname.err" && grep -q "2 already complete, 0 to render" "$t/byname.err"; then
  echo "ok   hvr batch with the avatar by name resumes the same job"
else
  echo "FAIL: hvr batch by name: $(cat "$t/byname.err")"; fails=$((fails + 1))
fi
echo "{\"avatar\": \"default_right\", \"poses\": [$pose, $pose], \"size\": 24, \"output_dir\": \"$t/job\"}" > "$t/other.json"
refused batch "$t/other.json" -- "holds the frames of another job"
[ "$(cksum < "$t/job/frame_000000.exr")" = "$before" ] || { echo "FAIL: a refused job changed the frames"; fails=$((fails + 1)); }
echo "{\"avatar\": \"nosuch\", \"poses\": [$pose], \"size\": 16, \"output_dir\": \"$t/job2\"}" > "$t/nosuch.json"
refused batch "$t/nosuch.json" -- "the job's \"avatar\" 'nosuch': no such file, and no shipped avatar of that name (shipped avatars, by name: default_right"
[ $fails -eq 0 ] && echo "PASS" || { echo "$fails failure(s)"; exit 1; }
