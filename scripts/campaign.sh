#!/usr/bin/env bash
# Training campaigns that span sessions (docs/campaigns.md): a run's resumable state lives in
# runs/NAME/ (git-ignored); its newest checkpoint, config and log are kept in campaigns/NAME/.
#   bash scripts/campaign.sh save NAME      runs/NAME -> campaigns/NAME (before a session ends)
#   bash scripts/campaign.sh restore NAME   campaigns/NAME -> runs/NAME (on a new machine)
# then resume with the same `humanfield train ...` command (docs/campaigns.md lists it).
set -euo pipefail
cd "$(dirname "$0")/.."
what=${1:?save or restore}
name=${2:?a run name, e.g. scan_start}
case "$what" in
  save)
    test -f "runs/$name/last.safetensors" || { echo "runs/$name/last.safetensors: nothing to save" >&2; exit 2; }
    mkdir -p "campaigns/$name"
    cp "runs/$name/last.safetensors" "runs/$name/config.json" "campaigns/$name/"
    # The log up to the checkpoint's step (a resumed run logs the steps after it again).
    step=$(.venv/bin/python -c "from safetensors import safe_open; print(safe_open('campaigns/$name/last.safetensors', 'pt').metadata()['step'])")
    .venv/bin/python -c "
import json, sys
lines = [l for l in open('runs/$name/log.jsonl') if l.strip() and json.loads(l)['step'] <= $step]
open('campaigns/$name/log.jsonl', 'w').writelines(lines)"
    echo "saved runs/$name -> campaigns/$name ($(du -h "campaigns/$name/last.safetensors" | cut -f1), step $step)"
    ;;
  restore)
    test -f "campaigns/$name/last.safetensors" || { echo "campaigns/$name: no saved campaign" >&2; exit 2; }
    if test -f "runs/$name/last.safetensors"; then echo "runs/$name already has a checkpoint; not overwritten" >&2; exit 2; fi
    mkdir -p "runs/$name"
    cp "campaigns/$name/last.safetensors" "campaigns/$name/config.json" "campaigns/$name/log.jsonl" "runs/$name/"
    echo "restored campaigns/$name -> runs/$name"
    ;;
  *) echo "usage: $0 save|restore NAME" >&2; exit 2 ;;
esac
