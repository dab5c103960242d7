# The study storage URL and the API token. Apply your own values, never these:
#   kubectl create secret generic ocptune \
#     --from-literal=OCPTUNE_STORAGE='postgresql://ocptune:PASSWORD@postgres:5432/ocptune' \
#     --from-literal=OCPTUNE_API_TOKEN="$(python -c 'import secrets; print(secrets.token_urlsafe(32))')"
apiVersion: v1
kind: Secret
metadata:
  name: ocptune
type: Opaque
stringData:
  OCPTUNE_STORAGE: postgresql://ocptune:change-me@postgres:5432/ocptune
  OCPTUNE_API_TOKEN: change-me-too
